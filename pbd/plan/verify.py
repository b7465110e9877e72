"""Checks of a C-space polyline along its whole length, not only at its vertices.

A plan's paths are polylines: the robot follows every point of every edge (formats.md,
pbd-plan/1). A straight C-space edge between two points on a curved C-surface (one that
turns theta) leaves the surface between them and can go into a support, however well its
end points lie. So a path is checked on a densified copy of it:

- :func:`densify` inserts points on each edge, evenly spaced, so that consecutive points are
  at most ``spacing`` apart in the task's C-space metric (``TaskGeometry.distance``, metres;
  theta weighted by ``theta_scale`` [m/rad], delta by ``delta_scale``);
- :func:`check_path` takes on that copy the deepest penetration of any support
  (:func:`pbd.task.clearance.max_penetration`, the exact vertex depth [m]) against a given
  geometry, and the largest |phi| [m] off a formation's C-surface
  (:class:`pbd.plan.csurface.CSurface`), and says where along the polyline each occurs.

:func:`onto_surface` makes a polyline follow its C-surface: it subdivides every edge whose
chord sags more than ``SAG`` (0.05 mm) from the surface at its midpoint, inserting the
midpoint projected onto the surface (:meth:`CSurface.project`), level by level (vectorised
over the edges), so that a curved stretch gets vertices where it curves and a straight one
none.

At the default spacing of 0.5 mm, a check that a path penetrates by at most 0.5 mm misses no
deeper excursion by more than about the spacing times the path's slope into the support.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pbd.plan.csurface import CSurface
from pbd.task.clearance import max_penetration
from pbd.task.contacts import FREE, parse_formation
from pbd.task.geometry import TaskGeometry

#: [m, C-space metric] default largest gap between checked points of a polyline
SPACING = 5e-4
#: [m] deepest penetration of a support a path may show and count as obstacle-free
PENETRATION = 5e-4
#: [m] farthest from its C-surface a path may be and count as on it
ON_SURFACE = 1.5e-3
#: [m, C-space metric] largest sag of a chord from its C-surface at its midpoint that
#: :func:`onto_surface` leaves without a vertex
SAG = 5e-5


def densify_at(path: np.ndarray, task: TaskGeometry, spacing: float = SPACING) -> tuple[np.ndarray, np.ndarray]:
    """Points on the polyline ``path`` (N, 4), at most ``spacing`` [m, C-space metric] apart,
    every vertex of ``path`` kept in order, and where each lies along it: (M, 4) points and
    (M,) positions ``k + t`` (on edge k, fraction t of the way from vertex k to k + 1)."""
    path = np.atleast_2d(np.asarray(path, dtype=float))
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 m, got {spacing!r}")
    if len(path) < 2:
        return path.copy(), np.zeros(len(path))
    gaps = task.distance(path[1:], path[:-1])
    pieces = np.maximum(np.ceil(gaps / spacing), 1).astype(int)
    pieces += gaps / pieces > spacing  # where the division rounded down
    edge = np.repeat(np.arange(len(gaps)), pieces)
    # j / pieces for j = 0 .. pieces - 1 on each edge
    first = np.r_[0, np.cumsum(pieces)[:-1]]
    t = (np.arange(len(edge)) - first[edge]) / pieces[edge]
    pts = path[edge] + t[:, None] * (path[edge + 1] - path[edge])
    pts = np.vstack([pts, path[-1:]])
    where = np.r_[edge + t, len(gaps)]
    return pts, where


def densify(path: np.ndarray, task: TaskGeometry, spacing: float = SPACING) -> np.ndarray:
    """The polyline ``path`` (N, 4) with points inserted on its edges so that consecutive
    points are at most ``spacing`` [m, C-space metric] apart; its own points kept, in order,
    end points included (vectorised)."""
    return densify_at(path, task, spacing)[0]


@dataclass(frozen=True)
class PathCheck:
    """A polyline checked along its length.

    depth [m]: deepest penetration of any support (0 if none, nan if no geometry was given);
    depth_at: where (edge index + fraction along it, see :func:`densify_at`);
    off [m]: largest |phi| off the formation's C-surface (0 for free space or no surface);
    off_at: where; points: how many points were checked; spacing [m]: their largest gap."""

    depth: float
    depth_at: float
    off: float
    off_at: float
    points: int
    spacing: float

    def free(self, tolerance: float) -> bool:
        """No support penetrated by more than ``tolerance`` [m] anywhere along the path."""
        return bool(self.depth <= tolerance)

    def on_surface(self, tolerance: float) -> bool:
        """Within ``tolerance`` [m] of its C-surface everywhere along the path."""
        return bool(self.off <= tolerance)


def check_path(path: np.ndarray, task: TaskGeometry, geometry: TaskGeometry | None = None,
               surface: CSurface | None = None, spacing: float = SPACING) -> PathCheck:
    """Deepest penetration [m] of ``geometry``'s supports and largest |phi| [m] off
    ``surface`` along the whole polyline ``path`` (N, 4), checked at points at most
    ``spacing`` [m] apart in ``task``'s C-space metric."""
    return check_paths([path], task, geometry, [surface], spacing)[0]


def check_paths(paths: list[np.ndarray], task: TaskGeometry, geometry: TaskGeometry | None,
                surfaces: list[CSurface | None], spacing: float = SPACING) -> list[PathCheck]:
    """:func:`check_path` of each path against ``geometry`` and its own surface, with one
    penetration evaluation over all their checked points (a point's depth is its own, so the
    same checks at a fraction of the calls)."""
    dense = [densify_at(p, task, spacing) for p in paths]
    ends = np.cumsum([0] + [len(pts) for pts, _ in dense])
    pen = max_penetration(geometry, np.vstack([pts for pts, _ in dense])) \
        if geometry is not None and ends[-1] else np.zeros(0)
    out = []
    for (pts, where), surface, a, b in zip(dense, surfaces, ends[:-1], ends[1:]):
        depth, depth_at = float("nan"), float("nan")
        if geometry is not None and b > a:
            k = int(np.argmax(pen[a:b]))
            depth, depth_at = float(pen[a + k]), float(where[k])
        off, off_at = 0.0, 0.0
        if surface is not None and surface.contacts and len(pts):
            dev = np.abs(surface.phi(pts)).max(axis=1)
            k = int(np.argmax(dev))
            off, off_at = float(dev[k]), float(where[k])
        out.append(PathCheck(depth, depth_at, off, off_at, len(pts), spacing))
    return out


def true_surface(geometry: TaskGeometry, state: str) -> CSurface:
    """The C-surface of a formation with the parameters its geometry gives (the truth, for
    evaluation, or the nominal task's); free space has no contacts."""
    contacts = () if state == FREE else tuple(sorted(parse_formation(state, geometry)))
    return CSurface(geometry, contacts, tuple(c.truth_params(geometry) for c in contacts))


def onto_surface(path: np.ndarray, surface: CSurface, task: TaskGeometry, sag: float = SAG,
                 max_levels: int = 16) -> np.ndarray:
    """The polyline ``path`` (N, 4) with every edge whose midpoint lies more than ``sag`` [m,
    C-space metric] from ``surface`` split there, the midpoint projected onto the surface,
    until no edge sags more or ``max_levels`` halvings were made. Vertices are kept as they
    are; a midpoint whose projection does not converge is not inserted (its edge stays a
    chord, which a check then finds)."""
    x = np.atleast_2d(np.asarray(path, dtype=float))
    if not surface.contacts or len(x) < 2:
        return x.copy()
    for _ in range(max_levels):
        mid = 0.5 * (x[:-1] + x[1:])
        on, ok = surface.project(mid)
        split = np.flatnonzero(ok & (task.distance(mid, on) > sag))
        if not len(split):
            break
        x = np.insert(x, split + 1, on[split], axis=0)
    return x
