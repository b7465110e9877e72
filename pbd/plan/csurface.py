"""A C-surface of a contact formation: the intersection of its primitive C-surfaces, each
given by fitted parameters (b, c, d, e, f), with closest-point projection in the task's
C-space metric.

The formation's contacts are evaluated together (:class:`pbd.task.surfaces.SurfaceStack`,
stacked once per surface) and the projection is one batched Gauss-Newton over all points,
with minimum-norm steps from the m x m normal matrix of the constraints (m <= 4 contacts):
closed form for one contact, a batched symmetric eigen-decomposition otherwise. Lengths in
[m], angles in [rad].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from pbd.task.contacts import PrimitiveContact
from pbd.task.geometry import TaskGeometry
from pbd.task.surfaces import SurfaceStack

# Constraint directions whose eigenvalue in J W^-2 J^T is below this fraction of the largest
# are treated as redundant (gradients dependent to within about 1 %). A formation with two
# flat contacts (body flat on the floor, head flat on the ceiling) constrains its tilt twice;
# fitted equations are never exactly parallel, and satisfying both exactly would need steps
# of centimetres along the small eigenvector (seen on the default demonstrations: 18 % of a
# flat-flat state's points converged, moves up to 0.4 m; with this threshold all converge,
# within 0.1 mm of every equation, moving 0.07 mm along the support). Genuine formations of
# this task show ratios above 5e-2, such near-redundant ones below 1e-5.
REDUNDANT_RCOND = 1e-4


def _eigen_multipliers(a: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Minimum-norm lam (m, N) by the eigen-decomposition of a (m, m, N): any m."""
    w, v = np.linalg.eigh(a.transpose(2, 0, 1))
    keep = w > REDUNDANT_RCOND * np.max(np.abs(w), axis=1, keepdims=True)
    winv = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    coef = np.einsum("nji,jn->ni", v, rhs) * winv  # rhs in the eigenbasis, scaled
    return np.einsum("nij,nj->in", v, coef)


def _two_by_two_multipliers(a: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Minimum-norm lam (2, N) for 2 x 2 a (2, 2, N): where both eigenvalues are kept (the
    small one, det / the large one, above ``REDUNDANT_RCOND`` times the large one) the
    inverse in closed form, elsewhere the eigen-decomposition."""
    p, r, s = a[0, 0], a[0, 1], a[1, 1]
    big = 0.5 * (p + s) + np.hypot(0.5 * (p - s), r)
    det = p * s - r * r
    full = (big > 0) & (det > REDUNDANT_RCOND * big * big)  # small / big > rcond, both positive
    safe = np.where(full, det, 1.0)
    lam = np.stack([s * rhs[0] - r * rhs[1], p * rhs[1] - r * rhs[0]]) / safe
    if not full.all():
        rest = ~full
        lam[:, rest] = _eigen_multipliers(a[:, :, rest], rhs[:, rest])
    return lam


def min_norm_multipliers(a: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Minimum-norm solutions lam (m, N) of a lam = rhs for symmetric positive semi-definite
    a (m, m, N), component-major: the pseudo-inverse keeping the eigen-directions whose
    eigenvalue exceeds ``REDUNDANT_RCOND`` times the largest (units those of rhs over a's).
    Closed form for m = 1 and, where well conditioned, m = 2; a batched eigen-decomposition
    otherwise."""
    m = a.shape[0]
    if m == 1:
        w = a[0, 0]
        keep = w > REDUNDANT_RCOND * np.abs(w)
        return np.where(keep, rhs[0] / np.where(keep, w, 1.0), 0.0)[None]
    if m == 2:
        return _two_by_two_multipliers(a, rhs)
    return _eigen_multipliers(a, rhs)


@dataclass(frozen=True)
class CSurface:
    """contacts and their parameters (dicts b, c, d, e, f); the empty set is free space."""

    task: TaskGeometry
    contacts: tuple[PrimitiveContact, ...]
    params: tuple[dict, ...]

    @cached_property
    def stack(self) -> SurfaceStack:
        """The contacts' parameters stacked for evaluation together."""
        return SurfaceStack.of([c.type for c in self.contacts], [c.part for c in self.contacts], self.params,
                               self.task)

    def phi(self, q: np.ndarray) -> np.ndarray:
        """(N, m) signed distances [m] of configurations q (N, 4) from each primitive surface."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if not self.contacts:
            return np.zeros((len(q), 0))
        return self.stack.phi(q)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(N, m, 4) gradients of phi with respect to q."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if not self.contacts:
            return np.zeros((len(q), 0, 4))
        return self.stack.phi_and_gradient(q)[1]

    def along(self, q: np.ndarray) -> np.ndarray:
        """(N, m) where along its edge line each contact touches [m]: the contact point's
        coordinate in the line's direction (task frame for VE, the part's frame for EV)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if not self.contacts:
            return np.zeros((len(q), 0))
        return self.stack.along(q)

    def project(self, q: np.ndarray, iterations: int = 60, tol: float = 1e-13,
                feasible: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
        """Closest points on the surface in the C-space metric, and whether each converged.

        Minimises |W (x - q)| subject to phi(x) = 0 by Gauss-Newton on the linearised
        constraints (minimum-norm steps, so redundant and nearly redundant contacts are fine:
        ``REDUNDANT_RCOND``), until the points stop moving (every coordinate by less than
        ``tol`` [m, rad] in a step). q: (N, 4). Fitted surfaces of a redundant formation
        (e.g. base flat on the floor and head flat on the ceiling) need not meet exactly: a
        point counts as converged when every |phi| is within ``feasible`` [m].

        The head's compression delta stays within [0, delta_max]: where the closest point
        would need it beyond (the head sprung out as the spindle left a head contact), it is
        held at that bound and the point projected in (y, z, theta) alone.
        """
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if not self.contacts or not len(q):
            return q.copy(), np.ones(len(q), dtype=bool)
        winv2 = 1.0 / self.task.metric_weights ** 2
        x = self._gauss_newton(q, winv2, iterations, tol)
        dmax = self.task.head.delta_max
        held = (x[:, 3] < 0.0) | (x[:, 3] > dmax)
        x[:, 3] = np.clip(x[:, 3], 0.0, dmax)
        ok = np.max(np.abs(self.stack.phi(x)), axis=1) < feasible
        redo = np.flatnonzero(held & ~ok)
        if len(redo):
            start = q[redo].copy()
            start[:, 3] = x[redo, 3]
            frozen = winv2.copy()
            frozen[3] = 0.0
            x[redo] = self._gauss_newton(start, frozen, iterations, tol)
            ok[redo] = np.max(np.abs(self.stack.phi(x[redo])), axis=1) < feasible
        return x, ok

    def _gauss_newton(self, q: np.ndarray, winv2: np.ndarray, iterations: int, tol: float) -> np.ndarray:
        """The minimum-norm Gauss-Newton iteration of :meth:`project` from q (N, 4), with
        inverse squared metric weights ``winv2`` (4,) (0 holds a coordinate); returns (N, 4)."""
        stack = self.stack
        winv2 = winv2[:, None, None]
        qt = np.ascontiguousarray(q.T)  # (4, N): every operation below over contiguous rows
        x = qt
        active = None  # indices of the points still moving (None: all); converged ones are left alone
        xa, qa = qt, qt
        for _ in range(iterations):
            phi, jac = stack.components(xa)  # (m, N), (4, m, N)
            jw = jac * winv2
            a = (jw[:, :, None] * jac[:, None]).sum(axis=0)  # J W^-2 J^T, (m, m, N)
            rhs = (jac * (xa - qa)[:, None]).sum(axis=0) - phi
            x_new = qa + (jw * min_norm_multipliers(a, rhs)[None]).sum(axis=1)
            moving = np.abs(x_new - xa).max(axis=0) >= tol  # stationary: the offset is normal to the surface
            if active is None:
                x = x_new
                active = np.flatnonzero(moving)
                if len(active) == len(q):
                    active, xa = None, x
                    continue
            else:
                x[:, active] = x_new
                active = active[moving]
            if not len(active):
                break
            xa, qa = x[:, active], qt[:, active]
        return x.T.copy()
