"""Quasi-static contact model of a person holding the spindle with a compliant grip.

The hand commands a configuration ``q_cmd``; the grip is a spring (stiffness ``K``) between
the commanded and the actual body pose, and the head's spring pushes it out along its axis.
The actual configuration is the one of least elastic energy that does not penetrate a
support::

    minimise   1/2 (q - q_cmd)^T K (q - q_cmd)
    subject to phi_i(q) >= 0 for every primitive contact i near touching,
               0 <= delta <= delta_max.

It is solved by sequential linearisation from the previous sample's configuration. Each
linearised step is a least-distance programme (LDP) solved exactly with Lawson & Hanson's
reduction to non-negative least squares (scipy.optimize.nnls), which stays well defined when
the active contacts are redundant (rank-deficient), e.g. a corner jammed against two faces.
The LDP multipliers are the contact forces [N].

Which inequality stands for a vertex near a polygon depends on where the vertex is: outside
the polygon, every edge whose segment it projects onto and lies within ``activation`` of;
inside (a step overshot), the nearest edge, or both edges at the nearest vertex when that is
a concave corner (whose free space is the intersection of the two half-planes).

Decisions that round-off cannot flip. The solutions put vertices exactly on edges and corners
(a gap of 1e-16 m either way), which is where every side-of-a-boundary test would otherwise be
decided by the last bit of floating point, and so by the CPU and the BLAS kernel. So every such
test has a tolerance far above round-off and far below the geometry (``boundary``, 1e-9 m): a
point that close to a polygon's boundary is on it (the outside branch, with its edges' ends
widened by the same amount), and two alternatives at a vertex-vertex touch whose energies agree
to ``energy_tie`` [J] are a tie, broken by their order in the contact catalogue rather than by
which rounding came out lower.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import nnls

from pbd.errors import SimulationError, WedgedError
from pbd.task.contacts import ContactCatalogue, PrimitiveContact
from pbd.task.geometry import PARTS, TaskGeometry
from pbd.task.planar import points_in_polygon


#: largest relative residual of the force balance (the Tikhonov term leaves about 5e-8)
BALANCE_TOLERANCE = 1e-6


@dataclass(frozen=True)
class GripModel:
    """Stiffnesses of the quasi-static model.

    translation: hand grip, translational [N/m]
    rotation: hand grip, rotational [N*m/rad]
    spring: head spring [N/m]; preload: head spring pre-compression [m]
    """

    translation: float = 1500.0
    rotation: float = 30.0
    spring: float = 120.0
    preload: float = 0.004

    @property
    def stiffness(self) -> np.ndarray:
        return np.array([self.translation, self.translation, self.rotation, self.spring])


@dataclass
class ContactState:
    """Result of one projection: configuration, touching contacts and their forces [N]."""

    q: np.ndarray
    contacts: list[PrimitiveContact] = field(default_factory=list)
    forces: np.ndarray = field(default_factory=lambda: np.zeros(0))
    phi: np.ndarray = field(default_factory=lambda: np.zeros(0))


class _EdgeSet:
    """Edges of several polygons stacked into arrays, for one vectorised distance query."""

    def __init__(self, polygons):
        self.starts = np.concatenate([p.edge_starts for p in polygons])
        self.dirs = np.concatenate([p.edge_directions for p in polygons])
        self.lengths = np.concatenate([p.edge_lengths for p in polygons])
        self.normals = np.concatenate([p.normals for p in polygons])
        self.owner = np.concatenate([np.full(p.n, i) for i, p in enumerate(polygons)])
        self.cols = [np.flatnonzero(self.owner == i) for i in range(len(polygons))]
        self.polygons = list(polygons)

    def query(self, pts: np.ndarray):
        """t (fraction along each edge), distance to each segment and signed line distance
        [m] of points (P, 2) to every edge, each (P, E)."""
        rel = pts[:, None, :] - self.starts[None, :, :]
        along = rel[..., 0] * self.dirs[:, 0] + rel[..., 1] * self.dirs[:, 1]
        phi = rel[..., 0] * self.normals[:, 0] + rel[..., 1] * self.normals[:, 1]
        t = along / self.lengths
        over = np.clip(along, 0.0, self.lengths) - along
        dist = np.sqrt(phi * phi + over * over)
        return t, dist, phi


class QuasiStaticContact:
    """Projects commanded configurations onto the non-penetrating set of a task.

    activation: distance [m] below which a vertex-edge pair enters the linearisation
    max_step: largest change of (y, z) [m] (and theta*0.1 m/rad) per iteration, a trust region
    touch: gap |phi| [m] up to which a contact bearing no force still counts as touching
    vertex_touch: distance [m] from an edge's end within which a foot point counts as the
    vertex itself (a vertex-vertex touch)
    boundary: distance [m] from a polygon's boundary within which a point counts as on it
    energy_tie: energy difference [J] below which two constraint choices are a tie
    force_split: Tikhonov weight, relative to the constraint scale, that picks the least-norm
    forces of a statically indeterminate contact set (see :meth:`contact_forces`)
    """

    def __init__(self, task: TaskGeometry, grip: GripModel | None = None, activation: float = 3e-3,
                 max_step: float = 2e-3, touch: float = 1e-6, max_iterations: int = 60,
                 vertex_touch: float = 1e-7, boundary: float = 1e-9, energy_tie: float = 1e-12,
                 force_split: float = 1e-6):
        self.task = task
        self.vertex_touch, self.boundary, self.energy_tie = vertex_touch, boundary, energy_tie
        self.force_split = force_split
        self.grip = grip or GripModel()
        self.activation, self.max_step, self.touch, self.max_iterations = activation, max_step, touch, max_iterations
        self.catalogue = ContactCatalogue(task)
        self.sqrt_k = np.sqrt(self.grip.stiffness)
        # largest distance of a spindle vertex from the body origin, over the head's stroke
        self.reach = max(float(np.max(np.linalg.norm(task.body.polygon.vertices, axis=1))),
                         float(np.max(np.linalg.norm(task.head.polygon.vertices + task.head.origin, axis=1))))
        cat = self.catalogue.index
        polys = [s.polygon for s in task.supports]
        self.support_edges = _EdgeSet(polys)
        self.support_vertices = np.concatenate([p.vertices for p in polys])
        sv_owner = np.concatenate([np.full(p.n, i) for i, p in enumerate(polys)])
        sv_local = np.concatenate([np.arange(p.n) for p in polys])
        self.sv_owner, self.sv_local = sv_owner, sv_local
        self.sv_convex = np.concatenate([p.convex_vertices for p in polys])
        se_local = np.concatenate([np.arange(p.n) for p in polys])
        self.part_edges = {p: _EdgeSet([task.part_polygon(p)]) for p in PARTS}
        # catalogue index of (part vertex i, global support edge g) and (global support vertex j, part edge k)
        self.ve_index, self.ev_index = {}, {}
        for p in PARTS:
            n = task.part_polygon(p).n
            names = [s.name for s in task.supports]
            self.ve_index[p] = np.array([[cat[PrimitiveContact("VE", p, names[o], i, int(k))]
                                          for o, k in zip(self.support_edges.owner, se_local)] for i in range(n)])
            self.ev_index[p] = np.array([[cat[PrimitiveContact("EV", p, names[o], int(j), k)] for k in range(n)]
                                         for o, j in zip(sv_owner, sv_local)])
        # Per-contact arrays (catalogue order) for evaluating phi and its gradient.
        m = len(self.catalogue)
        self.c_is_ev = np.zeros(m, dtype=bool)
        self.c_is_head = np.zeros(m, dtype=bool)
        self.c_vertex = np.zeros((m, 2))
        self.c_normal = np.zeros((m, 2))
        self.c_offset = np.zeros(m)
        for i, c in enumerate(self.catalogue.contacts):
            par = c.truth_params(task)
            self.c_is_ev[i] = c.type == "EV"
            self.c_is_head[i] = c.part == "head"
            self.c_vertex[i] = par["c"], par["d"]
            self.c_normal[i] = par["e"], par["f"]
            self.c_offset[i] = par["b"]

    # --- constraints ------------------------------------------------------------------------

    def _pick(self, t, dist, phi, inside, near, lengths, convex_start, convex_end):
        """Selection (P, E) of points against the E edges (in order) of one polygon.

        inside, near: (P,) the point is inside the polygon / within activation of it.
        lengths: (E,) edge lengths [m]; convex_start/convex_end: (E,) whether each edge's
        first/last vertex is a convex corner.

        An outside point whose foot on an edge is that edge's convex end vertex is a
        vertex-vertex touch: the free space there is a union of half-planes, and holding
        the point to any one edge line would jam it at the corner, so such pairs are left
        out (the pairs on either side take over as soon as the point moves).
        """
        sel = np.zeros(t.shape, dtype=bool)
        out = near & ~inside
        if out.any():
            to, lo, on = t[out], self.vertex_touch / lengths, self.boundary / lengths
            at_convex_end = ((to <= lo) & convex_start) | ((to >= 1 - lo) & convex_end)
            sel[out] = ((to >= -on) & (to <= 1 + on) & ~at_convex_end & (phi[out] >= -self.boundary)
                        & (dist[out] <= self.activation))
        ne = t.shape[1]
        for i in np.flatnonzero(inside):
            k = int(np.argmin(dist[i]))
            if 0 < t[i, k] < 1:
                sel[i, k] = True
            else:
                # the nearest boundary point is a vertex: a concave corner, keep both its edges
                j = k if t[i, k] <= 0 else (k + 1) % ne
                sel[i, (j - 1) % ne] = sel[i, j] = True
        return sel

    def _inside(self, pts: np.ndarray, vertices: np.ndarray, dist: np.ndarray, near: np.ndarray) -> np.ndarray:
        """(P,) points among ``near`` strictly inside a polygon by more than ``boundary`` [m];
        dist: (P, E) distances [m] of the points to the polygon's edges."""
        inside = np.zeros(len(pts), dtype=bool)
        inside[near] = points_in_polygon(pts[near], vertices) & (dist[near].min(axis=1) > self.boundary)
        return inside

    def select(self, q: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The vertex-edge pairs that constrain a configuration q.

        Returns (idx, groups): idx, catalogue indices of constraints that all apply; groups,
        one array per vertex-vertex touch of two convex corners, holding the edge lines
        that separate the two corners there: any one of them is the local constraint, and
        :meth:`project` takes the one that lets the spindle go where the hand pushes it.
        """
        task = self.task
        c, s = np.cos(q[2]), np.sin(q[2])
        r = np.array([[c, -s], [s, c]])
        chosen, groups = [], []
        se = self.support_edges
        for p in PARTS:
            poly = task.part_polygon(p)
            p0 = task.head_offset(q[3]) if p == "head" else np.zeros(2)
            pts = q[:2] + (p0 + poly.vertices) @ r.T
            t, dist, phi = se.query(pts)
            close = dist <= self.activation
            if close.any():
                sel = np.zeros(t.shape, dtype=bool)
                for o, spoly in enumerate(se.polygons):
                    cols = se.cols[o]
                    near = close[:, cols].any(axis=1)
                    if not near.any():
                        continue
                    inside = self._inside(pts, spoly.vertices, dist[:, cols], near)
                    sel[:, cols] = self._pick(t[:, cols], dist[:, cols], phi[:, cols], inside, near,
                                              spoly.edge_lengths, spoly.convex_vertices,
                                              np.roll(spoly.convex_vertices, -1))
                chosen.append(self.ve_index[p][sel])
                groups += self._vertex_touches(p, pts, r)
            local = (self.support_vertices - q[:2]) @ r - p0
            t, dist, phi = self.part_edges[p].query(local)
            near = (dist <= self.activation).any(axis=1)
            if near.any():
                inside = self._inside(local, poly.vertices, dist, near)
                chosen.append(self.ev_index[p][self._pick(t, dist, phi, inside, near, poly.edge_lengths,
                                                          poly.convex_vertices, np.roll(poly.convex_vertices, -1))])
        idx = np.unique(np.concatenate(chosen)) if chosen else np.zeros(0, dtype=int)
        return idx, groups

    def _vertex_touches(self, part: str, pts: np.ndarray, r: np.ndarray) -> list[np.ndarray]:
        """Separating edge lines of each convex part corner touching a convex support corner."""
        poly = self.task.part_polygon(part)
        gap = np.linalg.norm(pts[:, None, :] - self.support_vertices[None, :, :], axis=-1)
        out = []
        for i, j in zip(*np.nonzero(gap <= self.vertex_touch)):
            if not (poly.convex_vertices[i] and self.sv_convex[j]):
                continue
            n = poly.n
            d_part = pts[[(i - 1) % n, (i + 1) % n]] - pts[i]
            o, jl = self.sv_owner[j], self.sv_local[j]
            spoly = self.support_edges.polygons[o]
            cols = self.support_edges.cols[o]
            d_sup = spoly.vertices[[(jl - 1) % spoly.n, (jl + 1) % spoly.n]] - spoly.vertices[jl]
            cands = []
            for k in ((jl - 1) % spoly.n, jl):  # support edges at the support corner
                if np.all(d_part @ spoly.normals[k] >= -self.boundary):
                    cands.append(self.ve_index[part][i, cols[k]])
            for k in ((i - 1) % n, i):  # part edges at the part corner
                if np.all(d_sup @ (r @ poly.normals[k]) >= -self.boundary):
                    cands.append(self.ev_index[part][j, k])
            if cands:
                out.append(np.array(cands))
        return out

    def evaluate(self, idx: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """phi [m] and d phi / d q (m, 4) of the catalogue contacts idx at q."""
        c, s = np.cos(q[2]), np.sin(q[2])
        r, dr = np.array([[c, -s], [s, c]]), np.array([[-s, -c], [c, -s]])
        ev, head = self.c_is_ev[idx], self.c_is_head[idx]
        vert, normal, off = self.c_vertex[idx], self.c_normal[idx], self.c_offset[idx]
        p0 = np.where(head[:, None], self.task.head_offset(q[3]), 0.0)
        axis = self.task.head.axis
        phi = np.empty(len(idx))
        grad = np.zeros((len(idx), 4))
        # VE: n . (t + R (p0 + v)) - b
        pv = p0 + vert
        x = q[:2] + pv @ r.T
        phi_ve = np.einsum("ij,ij->i", x, normal) - off
        g_ve_th = np.einsum("ij,ij->i", pv @ dr.T, normal)
        g_ve_d = -(normal @ (r @ axis))
        # EV: m . (R^T (x_f - t) - p0) - b
        d = vert - q[:2]
        local = d @ r - p0
        phi_ev = np.einsum("ij,ij->i", local, normal) - off
        rm = normal @ r.T
        g_ev_th = np.einsum("ij,ij->i", normal @ dr.T, d)
        g_ev_d = normal @ axis
        phi[:] = np.where(ev, phi_ev, phi_ve)
        grad[:, :2] = np.where(ev[:, None], -rm, normal)
        grad[:, 2] = np.where(ev, g_ev_th, g_ve_th)
        grad[:, 3] = np.where(head, np.where(ev, g_ev_d, g_ve_d), 0.0)
        return phi, grad

    # --- projection -------------------------------------------------------------------------

    def _ldp_step(self, q: np.ndarray, q_cmd: np.ndarray, phi: np.ndarray, grad: np.ndarray):
        """One linearised step: dq minimising the energy subject to phi + grad dq >= 0."""
        dmax = self.task.head.delta_max
        g = np.vstack([grad, [[0, 0, 0, 1.0], [0, 0, 0, -1.0]]])
        h = np.concatenate([phi, [q[3], dmax - q[3]]])
        # x = sqrt(K) (q + dq - q_cmd); constraint g dq >= -h  <=>  E x >= f
        e = g / self.sqrt_k
        f = g @ (q - q_cmd) - h
        if np.all(f <= 0):
            return q_cmd - q, np.zeros(len(phi))
        m = np.vstack([e.T, f[None, :]])
        target = np.zeros(5)
        target[4] = 1.0
        u, _ = nnls(m, target, maxiter=200)
        resid = m @ u - target
        if resid[4] > -1e-12:
            raise WedgedError("contact constraints are infeasible (the spindle is wedged)")
        x = -resid[:4] / resid[4]
        lam = u / (-resid[4])
        return x / self.sqrt_k - (q - q_cmd), lam[: len(phi)]

    def travel(self, dq: np.ndarray) -> float:
        """Upper bound [m] on how far any point of the spindle moves for a change dq."""
        return float(np.hypot(dq[0], dq[1]) + self.reach * abs(dq[2]) + abs(dq[3]))

    def _solve(self, q: np.ndarray, q_cmd: np.ndarray, idx: np.ndarray):
        """Iterate the linearised step on a fixed constraint set.

        Stops when converged, or early (converged=False) once the spindle has travelled half
        the activation distance: beyond that, pairs outside idx could have come into contact.
        """
        q0 = q
        budget = 0.5 * self.activation
        for _ in range(self.max_iterations):
            phi, grad = self.evaluate(idx, q)
            dq, lam = self._ldp_step(q, q_cmd, phi, grad)
            size = self.travel(dq)
            if size < 1e-10:
                return q, phi, lam, True
            step = min(1.0, self.max_step / size)
            q_next = q + step * dq
            q_next[3] = min(max(q_next[3], 0.0), self.task.head.delta_max)
            if self.travel(q_next - q0) > budget:
                # go no further than the budget along this step, then re-select
                lo, hi = 0.0, 1.0
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    if self.travel(q + mid * step * dq - q0) > budget:
                        hi = mid
                    else:
                        lo = mid
                q_next = q + lo * step * dq
                q_next[3] = min(max(q_next[3], 0.0), self.task.head.delta_max)
                phi, _ = self.evaluate(idx, q_next)
                return q_next, phi, lam, False
            q = q_next
        raise SimulationError(f"contact projection did not converge (last step {size:.3g} m)")

    def energy(self, q: np.ndarray, q_cmd: np.ndarray) -> float:
        """Elastic energy [J] of the grip and the head spring at q for command q_cmd."""
        d = q - q_cmd
        return 0.5 * float(np.sum(self.grip.stiffness * d * d))

    def project(self, q_prev: np.ndarray, q_cmd: np.ndarray) -> ContactState:
        """The actual configuration for command q_cmd, starting from the previous one.

        q_prev: previous actual configuration (non-penetrating); q_cmd: commanded (may
        penetrate: the person presses). Returns the converged configuration with its touching
        contacts and their forces [N].
        """
        q = np.array(q_prev, dtype=float)
        q_cmd = np.array(q_cmd, dtype=float)
        q_cmd[3] = -self.grip.preload
        idx, groups = self.select(q)
        for _ in range(200):
            if groups:
                best = None
                for combo in itertools.product(*groups):
                    use = np.union1d(idx, np.array(combo, dtype=int))
                    res = self._solve(q, q_cmd, use)
                    e = self.energy(res[0], q_cmd)
                    if best is None or e < best[0] - self.energy_tie:
                        best = (e, use, res)
                use, (q_new, phi, lam, converged) = best[1], best[2]
            else:
                use = idx
                q_new, phi, lam, converged = self._solve(q, q_cmd, use)
            again, groups_again = self.select(q_new)
            allowed = np.concatenate([again] + groups_again) if groups_again else again
            q = q_new
            if (converged and np.all(np.isin(again, use)) and np.all(np.isin(use[lam > 1e-9], allowed))
                    and all(np.isin(g, use).any() for g in groups_again)):
                break
            idx, groups = again, groups_again
        else:
            raise SimulationError("contact set did not settle")
        touching = (lam > 1e-9) | (np.abs(phi) <= self.touch)
        contacts = [self.catalogue.contacts[i] for i in use[touching]]
        return ContactState(q, contacts, self.contact_forces(q, q_cmd, use[touching]), phi[touching])

    def contact_forces(self, q: np.ndarray, q_cmd: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Forces [N] of the touching contacts idx that balance the grip and the head spring at
        q for command q_cmd: the least-norm non-negative distribution.

        Where more contacts touch than the configuration has freedoms (an edge flush on an
        edge, a seated spindle) the split is statically indeterminate and the LDP's
        multipliers are one vertex of a set of solutions, picked by round-off. The least-norm
        one is unique and so varies continuously: the balance
        ``sum_i lam_i grad phi_i (+ the stroke stops) = K (q - q_cmd)`` solved by NNLS with a
        Tikhonov term ``force_split`` relative to the constraint scale.
        """
        if len(idx) == 0:
            return np.zeros(0)
        _, grad = self.evaluate(idx, q)
        dmax = self.task.head.delta_max
        stops = [row for row, gap in (([0, 0, 0, 1.0], q[3]), ([0, 0, 0, -1.0], dmax - q[3])) if gap <= self.touch]
        e = np.vstack([grad, *([stops] if stops else [])]) / self.sqrt_k
        alpha = self.force_split * float(np.abs(e).max())
        a = np.vstack([e.T, alpha * np.eye(len(e))])
        b = np.concatenate([self.sqrt_k * (q - q_cmd), np.zeros(len(e))])
        lam, _ = nnls(a, b, maxiter=50 * len(e))
        load = b[:4]
        residual = float(np.linalg.norm(e.T @ lam - load))
        if residual > BALANCE_TOLERANCE * max(float(np.linalg.norm(load)), 1e-12):
            raise SimulationError(f"the touching contacts cannot balance the grip (residual {residual:.2e} of "
                                  f"{float(np.linalg.norm(load)):.2e}, in sqrt(N*m))")
        return lam[: len(idx)]
