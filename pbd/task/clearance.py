"""Exact clearance and penetration between the spindle's parts and the supports.

For each (part, support) pair and each configuration:

- ``overlap``: the two polygons' interiors intersect (exact: a vertex strictly inside the
  other polygon, or two edges crossing properly);
- ``distance``: where they do not overlap, the Euclidean distance between them [m] (exact:
  for disjoint polygons it is attained between a vertex of one and an edge of the other);
- ``depth``: where they overlap, the vertex penetration depth [m]: the largest distance
  from a vertex of either polygon lying inside the other to that other's boundary. It is
  the depth of a corner pushed into a face, the only way quasi-static motion from free
  space penetrates; for crossings with no vertex inside it is 0 while ``overlap`` is True.
- ``signed``: ``distance`` where free, ``-depth`` where overlapping.

Vectorised over any number of configurations; the head and the body are not checked
against each other (the head slides inside the body).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pbd.task.geometry import PARTS, TaskGeometry
from pbd.task.planar import next_vertices, points_in_polygon, segment_projection, segments_cross


@dataclass(frozen=True)
class Clearance:
    """Per-pair results, arrays of shape (N, n_pairs); ``pairs`` names the columns."""

    pairs: tuple[tuple[str, str], ...]
    overlap: np.ndarray
    distance: np.ndarray
    depth: np.ndarray

    @property
    def signed(self) -> np.ndarray:
        return np.where(self.overlap, -self.depth, self.distance)

    @property
    def min_signed(self) -> np.ndarray:
        """Smallest signed clearance over all pairs, (N,) [m]."""
        return self.signed.min(axis=-1)

    @property
    def max_depth(self) -> np.ndarray:
        """Deepest penetration over all pairs, (N,) [m] (0 where nothing overlaps)."""
        return np.where(self.overlap, self.depth, 0.0).max(axis=-1)


def polygon_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Overlap, distance and vertex depth of polygons a (..., na, 2) and b (..., nb, 2).

    Returns three arrays of shape (...): overlap (bool), distance [m] (valid where not
    overlapping), depth [m] (valid where overlapping).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    shape = np.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    a = np.broadcast_to(a, shape + a.shape[-2:])
    b = np.broadcast_to(b, shape + b.shape[-2:])
    a_next, b_next = next_vertices(a), next_vertices(b)
    _, d_ab = segment_projection(a, b, b_next)  # a's vertices to b's edges (..., na, nb)
    _, d_ba = segment_projection(b, a, a_next)  # b's vertices to a's edges (..., nb, na)
    near_a = d_ab.min(axis=-1)  # (..., na) distance of each a vertex to b's boundary
    near_b = d_ba.min(axis=-1)
    a_in = points_in_polygon(a, b) & (near_a > 0)
    b_in = points_in_polygon(b, a) & (near_b > 0)
    cross = segments_cross(a, a_next, b, b_next).any(axis=(-1, -2))
    overlap = a_in.any(axis=-1) | b_in.any(axis=-1) | cross
    depth = np.maximum(np.where(a_in, near_a, 0.0).max(axis=-1), np.where(b_in, near_b, 0.0).max(axis=-1))
    distance = np.minimum(near_a.min(axis=-1), near_b.min(axis=-1))
    return overlap, distance, depth


def clearance(task: TaskGeometry, q: np.ndarray) -> Clearance:
    """Clearance of every (part, support) pair for configurations q (N, 4)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    pairs, ov, di, de = [], [], [], []
    for part in PARTS:
        verts = task.part_vertices(q, part)
        for s in task.supports:
            o, d, p = polygon_pair(verts, s.polygon.vertices)
            pairs.append((part, s.name))
            ov.append(o)
            di.append(d)
            de.append(p)
    return Clearance(tuple(pairs), np.stack(ov, -1), np.stack(di, -1), np.stack(de, -1))


def _in_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether points (..., 2) lie in the axis-aligned boxes [lo, hi] (..., 2) (broadcast)."""
    y, z = points[..., 0], points[..., 1]
    return (y >= lo[..., 0]) & (y <= hi[..., 0]) & (z >= lo[..., 1]) & (z <= hi[..., 1])


def _boxes_meet(lo: np.ndarray, hi: np.ndarray, lo2: np.ndarray, hi2: np.ndarray) -> np.ndarray:
    """Whether the boxes [lo, hi] (..., 2) and [lo2, hi2] (broadcast) share a point."""
    return ((lo[..., 0] <= hi2[..., 0]) & (hi[..., 0] >= lo2[..., 0])
            & (lo[..., 1] <= hi2[..., 1]) & (hi[..., 1] >= lo2[..., 1]))


def inside_depth(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Depth [m] of each point strictly inside a polygon: its distance to the polygon's
    boundary, 0 for a point outside (or on it). points: (M, 2); vertices: (n, 2), one
    polygon for every point, or (M, n, 2), a polygon per point. Points outside their
    polygon's bounding box are rejected before any edge is looked at. Each value is
    computed as :func:`polygon_pair` computes it (the same operations, so the same bits)."""
    points = np.asarray(points, dtype=float)
    vertices = np.asarray(vertices, dtype=float)
    out = np.zeros(len(points))
    near = np.flatnonzero(_in_box(points, vertices.min(axis=-2), vertices.max(axis=-2)))
    if not len(near):
        return out
    shared = vertices.ndim == 2
    cand, poly = points[near], (vertices if shared else vertices[near])
    inside = points_in_polygon(cand, poly) if shared else points_in_polygon(cand[:, None], poly)[:, 0]
    if inside.any():
        cand = cand[inside]
        poly = poly if shared else poly[inside]
        ends = next_vertices(poly)
        if shared:
            _, dist = segment_projection(cand, poly, ends)  # (K, n)
        else:
            _, dist = segment_projection(cand[:, None], poly, ends)  # (K, 1, n)
        out[near[inside]] = dist.reshape(len(cand), -1).min(axis=-1)
    return out


def max_penetration(task: TaskGeometry, q: np.ndarray) -> np.ndarray:
    """Deepest penetration over all (part, support) pairs, (N,) [m]: what
    ``clearance(task, q).max_depth`` gives, to the bit, for many configurations faster.

    The vertex depth is the largest distance from a vertex of either polygon inside the
    other to that other's boundary (edges crossing with no vertex inside have depth 0), so
    only vertices are tested: a pair whose bounding boxes do not meet is skipped; of the
    others, each part vertex inside the support's bounding box and each support vertex
    inside the part's bounding box is tested (:func:`inside_depth`).
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    out = np.zeros(len(q))
    for part in PARTS:
        verts = task.part_vertices(q, part)  # (N, nv, 2), task frame
        lo, hi = verts.min(axis=1), verts.max(axis=1)
        for s in task.supports:
            sv = s.polygon.vertices
            near = np.flatnonzero(_boxes_meet(lo, hi, sv.min(axis=0), sv.max(axis=0)))
            if not len(near):
                continue
            into_support = inside_depth(verts[near].reshape(-1, 2), sv).reshape(len(near), -1).max(axis=1)
            # support vertices in the part's bounding box, against the part where it is
            box = _in_box(sv[None], lo[near, None], hi[near, None])  # (M, ns)
            rows, cols = np.nonzero(box)
            depth = np.maximum(out[near], into_support)
            if len(rows):
                np.maximum.at(depth, rows, inside_depth(sv[cols], verts[near[rows]]))
            out[near] = depth
    return out
