"""Several primitive C-surfaces evaluated together: phi [m] and its gradient for m contacts
and N configurations in a handful of numpy operations.

The equations are those of :mod:`pbd.task.contacts` (task-geometry.md, "Primitive contacts and
their equations"), written with the paper's five parameters per contact, vertex ``(c, d)``,
unit normal ``(e, f)``, offset ``b`` [m], and ``p0`` the head frame's origin in the body frame
(``origin - delta * axis``) for a head contact, 0 for a body contact:

====  ============================================
type  phi(q) [m]
====  ============================================
VE    n . ((y, z) + R (p0 + p)) - b
EV    (R m) . (x_f - (y, z)) - m . p0 - b
====  ============================================

Each is trigonometric-linear in q = (y, z, theta, delta): with ``u = (1, delta, y, z)``,

    phi(q) = u . C0 + cos(theta) u . C1 + sin(theta) u . C2,

so m contacts are three (4, m) coefficient blocks, fixed once from their parameters
(:meth:`SurfaceStack.of`), and phi, its gradient (d/dtheta swaps cos for -sin and sin for
cos; d/d(delta, y, z) are the blocks' rows) and the contact point's position along its edge
line (the same form with the line's direction in place of its normal) each cost one small
matrix product over the configurations. A projection onto a formation's surface evaluates
them dozens of times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pbd.task.geometry import TaskGeometry

#: u = (1, delta, y, z): the order of a coefficient block's rows
U_DELTA, U_Y, U_Z = 1, 2, 3


def _coefficients(ev: bool, head: float, vertex: np.ndarray, g: np.ndarray, offset: float,
                  origin: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(3, 4) blocks [C0, C1, C2] of ``g . x - offset`` for one contact, x the VE contact
    point in the task frame or the EV support vertex in the part's frame; g a unit vector
    (the edge's normal for phi, its direction for the position along it)."""
    g0, g1 = g
    c, d = vertex
    out = np.zeros((3, 4))
    if not ev:  # g . ((y, z) + R (p0 + p)) - offset, p0 + p = (c, d) + head (origin - delta axis)
        py, pz = c + head * origin[0], d + head * origin[1]
        out[0] = [-offset, 0.0, g0, g1]
        out[1, :2] = [g0 * py + g1 * pz, -head * (g0 * axis[0] + g1 * axis[1])]
        out[2, :2] = [g1 * py - g0 * pz, -head * (g1 * axis[0] - g0 * axis[1])]
    else:  # (R g) . (x_f - (y, z)) - g . p0 - offset, x_f = (c, d)
        out[0, :2] = [-head * (g0 * origin[0] + g1 * origin[1]) - offset, head * (g0 * axis[0] + g1 * axis[1])]
        out[1] = [g0 * c + g1 * d, 0.0, -g0, -g1]
        out[2] = [g0 * d - g1 * c, 0.0, g1, -g0]
    return out


@dataclass(frozen=True, eq=False)
class SurfaceStack:
    """m primitive C-surfaces as coefficient blocks: ``phi`` and ``along`` (3, 4, m) each,
    [block, u = (1, delta, y, z), contact], in [m] per unit of u."""

    phi_blocks: np.ndarray
    along_blocks: np.ndarray

    @classmethod
    def of(cls, types, parts, params, task: TaskGeometry) -> SurfaceStack:
        """Stack contacts given by their types ("VE"/"EV"), parts ("body"/"head") and
        parameter dicts (b, c, d, e, f)."""
        phi, along = [], []
        origin, axis = np.asarray(task.head.origin, dtype=float), np.asarray(task.head.axis, dtype=float)
        for t, part, p in zip(types, parts, params):
            if t not in ("VE", "EV"):
                raise ValueError(f"unknown contact type {t!r}")
            ev, head = t == "EV", 1.0 if part == "head" else 0.0
            vertex = np.array([float(p["c"]), float(p["d"])])
            e, f = float(p["e"]), float(p["f"])
            phi.append(_coefficients(ev, head, vertex, np.array([e, f]), float(p["b"]), origin, axis))
            along.append(_coefficients(ev, head, vertex, np.array([-f, e]), 0.0, origin, axis))
        shape = (3, 4, 0)
        return cls(np.stack(phi, axis=-1) if phi else np.zeros(shape),
                   np.stack(along, axis=-1) if along else np.zeros(shape))

    def __len__(self) -> int:
        return self.phi_blocks.shape[-1]

    @staticmethod
    def _terms(q: np.ndarray, blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """cos and sin of theta, (N, 1), and u . C_k for k = 0, 1, 2, as (3, N, m)."""
        u = np.empty((len(q), 4))
        u[:, 0] = 1.0
        u[:, U_DELTA] = q[:, 3]
        u[:, U_Y:] = q[:, :2]
        th = q[:, 2:3]
        return np.cos(th), np.sin(th), u, np.matmul(u, blocks)

    def phi(self, q: np.ndarray) -> np.ndarray:
        """(N, m) phi [m] of configurations q (N, 4)."""
        cs, sn, _, t = self._terms(np.asarray(q, dtype=float), self.phi_blocks)
        return t[0] + cs * t[1] + sn * t[2]

    def phi_and_gradient(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """phi (N, m) [m] and d phi / dq (N, m, 4) [m/m, m/m, m/rad, m/m]."""
        cs, sn, _, t = self._terms(np.asarray(q, dtype=float), self.phi_blocks)
        b = self.phi_blocks
        grad = np.empty(t.shape[1:] + (4,))
        # d/d(delta, y, z): the rows of the blocks, each under its cos or sin
        d_u = b[0, 1:][None] + cs[:, :, None] * b[1, 1:][None] + sn[:, :, None] * b[2, 1:][None]  # (N, 3, m)
        grad[..., 0] = d_u[:, U_Y - 1]
        grad[..., 1] = d_u[:, U_Z - 1]
        grad[..., 2] = cs * t[2] - sn * t[1]
        grad[..., 3] = d_u[:, U_DELTA - 1]
        return t[0] + cs * t[1] + sn * t[2], grad

    def components(self, qt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """phi and its gradient component-major, for configurations given as rows qt (4, N)
        = (y, z, theta, delta): phi (m, N) [m] and the gradient (4, m, N), its first axis
        d/d(y, z, theta, delta). Every operation then runs over N contiguous numbers (the
        projection's inner loop)."""
        n = qt.shape[1]
        ut = np.empty((4, n))
        ut[0] = 1.0
        ut[U_DELTA] = qt[3]
        ut[U_Y:] = qt[:2]
        cs, sn = np.cos(qt[2]), np.sin(qt[2])
        b = self.phi_blocks
        t = np.matmul(b.transpose(0, 2, 1), ut)  # (3, m, N)
        grad = np.empty((4,) + t.shape[1:])
        d_u = b[0, 1:, :, None] + cs * b[1, 1:, :, None] + sn * b[2, 1:, :, None]  # (3, m, N): d/d(delta, y, z)
        grad[0] = d_u[U_Y - 1]
        grad[1] = d_u[U_Z - 1]
        grad[2] = cs * t[2] - sn * t[1]
        grad[3] = d_u[U_DELTA - 1]
        return t[0] + cs * t[1] + sn * t[2], grad

    def along(self, q: np.ndarray) -> np.ndarray:
        """(N, m) where along its edge line each contact touches [m]: the contact point's
        coordinate in the line's direction (-f, e), in the task frame for VE and in the
        part's frame for EV."""
        cs, sn, _, t = self._terms(np.asarray(q, dtype=float), self.along_blocks)
        return t[0] + cs * t[1] + sn * t[2]
