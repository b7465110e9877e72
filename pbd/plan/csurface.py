"""A C-surface of a contact formation: the intersection of its primitive C-surfaces, each
given by fitted parameters (b, c, d, e, f), with closest-point projection in the task's
C-space metric.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pbd.task.contacts import PrimitiveContact, surface_gradient, surface_phi
from pbd.task.geometry import TaskGeometry

# Constraint directions whose eigenvalue in J W^-2 J^T is below this fraction of the largest
# are treated as redundant (gradients dependent to within about 1 %). A formation with two
# flat contacts (body flat on the floor, head flat on the ceiling) constrains its tilt twice;
# fitted equations are never exactly parallel, and satisfying both exactly would need steps
# of centimetres along the small eigenvector (seen on the default demonstrations: 18 % of a
# flat-flat state's points converged, moves up to 0.4 m; with this threshold all converge,
# within 0.1 mm of every equation, moving 0.07 mm along the support). Genuine formations of
# this task show ratios above 5e-2, such near-redundant ones below 1e-5.
REDUNDANT_RCOND = 1e-4


@dataclass(frozen=True)
class CSurface:
    """contacts and their parameters (dicts b, c, d, e, f); the empty set is free space."""

    task: TaskGeometry
    contacts: tuple[PrimitiveContact, ...]
    params: tuple[dict, ...]

    def phi(self, q: np.ndarray) -> np.ndarray:
        """(N, m) signed distances [m] of configurations q (N, 4) from each primitive surface."""
        q = np.atleast_2d(q)
        if not self.contacts:
            return np.zeros((len(q), 0))
        return np.stack([surface_phi(c.type, c.part, p, q, self.task) for c, p in zip(self.contacts, self.params)],
                        axis=1)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(N, m, 4) gradients of phi with respect to q."""
        q = np.atleast_2d(q)
        if not self.contacts:
            return np.zeros((len(q), 0, 4))
        return np.stack([surface_gradient(c.type, c.part, p, q, self.task)
                         for c, p in zip(self.contacts, self.params)], axis=1)

    def along(self, q: np.ndarray) -> np.ndarray:
        """(N, m) where along its edge line each contact touches [m]: the contact point's
        coordinate in the line's direction (task frame for VE, the part's frame for EV)."""
        q = np.atleast_2d(q)
        out = np.zeros((len(q), len(self.contacts)))
        c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
        for j, (con, p) in enumerate(zip(self.contacts, self.params)):
            tangent = np.array([-p["f"], p["e"]])
            vert = np.array([p["c"], p["d"]])
            p0 = self.task.head_offset(q[:, 3]) if con.part == "head" else np.zeros((len(q), 2))
            if con.type == "VE":
                pv = p0 + vert
                x = q[:, :2] + np.column_stack([c * pv[:, 0] - s * pv[:, 1], s * pv[:, 0] + c * pv[:, 1]])
            else:
                d = vert - q[:, :2]
                x = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]) - p0
            out[:, j] = x @ tangent
        return out

    def project(self, q: np.ndarray, iterations: int = 60, tol: float = 1e-13,
                feasible: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
        """Closest points on the surface in the C-space metric, and whether each converged.

        Minimises |W (x - q)| subject to phi(x) = 0 by Gauss-Newton on the linearised
        constraints (minimum-norm steps, so redundant and nearly redundant contacts are fine:
        ``REDUNDANT_RCOND``), until the points stop moving. q: (N, 4). Fitted surfaces of a
        redundant formation (e.g. base flat on the floor and head flat on the ceiling) need
        not meet exactly: a point counts as converged when every |phi| is within
        ``feasible`` [m].
        """
        q = np.atleast_2d(np.asarray(q, dtype=float))
        x = q.copy()
        if not self.contacts:
            return x, np.ones(len(q), dtype=bool)
        winv2 = 1.0 / self.task.metric_weights ** 2
        active = np.arange(len(q))  # points still moving: converged ones are left alone
        for _ in range(iterations):
            xa, qa = x[active], q[active]
            phi = self.phi(xa)
            jac = self.jacobian(xa)
            jw = jac * winv2[None, None, :]
            a = np.einsum("nij,nkj->nik", jw, jac)
            rhs = np.einsum("nij,nj->ni", jac, xa - qa) - phi
            # minimum-norm multipliers: pseudo-inverse of the symmetric a by its eigenvalues
            w, v = np.linalg.eigh(a)
            keep = w > REDUNDANT_RCOND * np.max(np.abs(w), axis=1, keepdims=True)
            winv = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
            lam = np.einsum("nij,nj,nkj,nk->ni", v, winv, v, rhs)
            x_new = qa + np.einsum("nij,ni->nj", jw, lam)
            step = np.max(np.abs(x_new - xa), axis=1)
            x[active] = x_new
            active = active[step >= tol]  # feasible and stationary: the offset is normal to the surface
            if not len(active):
                break
        x[:, 3] = np.clip(x[:, 3], 0.0, self.task.head.delta_max)
        return x, np.max(np.abs(self.phi(x)), axis=1, initial=0.0) < feasible
