"""Vectorised planar primitives: point-segment distances and point-in-polygon.

All functions broadcast over leading axes so that many configurations are handled in one
numpy call; lengths in [m].
"""

from __future__ import annotations

import numpy as np


def segment_projection(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project points onto segments.

    points: (..., P, 2); a, b: (S, 2) segment ends (or broadcastable to (..., S, 2)).
    Returns (t, dist): t (..., P, S) the unclamped parameter along a->b (0 at a, 1 at b),
    dist (..., P, S) the Euclidean distance from each point to each segment [m].
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    # by components, not einsum: the same sums in the same order, several times faster
    d0, d1 = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]  # (..., S)
    ll = d0 * d0 + d1 * d1
    p0, p1 = points[..., :, None, 0], points[..., :, None, 1]  # (..., P, 1)
    a0, a1 = a[..., None, :, 0], a[..., None, :, 1]  # (..., 1, S)
    d0, d1 = d0[..., None, :], d1[..., None, :]
    t = ((p0 - a0) * d0 + (p1 - a1) * d1) / ll[..., None, :]
    tc = np.clip(t, 0.0, 1.0)
    e0, e1 = p0 - (a0 + tc * d0), p1 - (a1 + tc * d1)
    return t, np.sqrt(e0 * e0 + e1 * e1)


def next_vertices(vertices: np.ndarray) -> np.ndarray:
    """Each polygon's vertices (..., n, 2) shifted by one, vertex k + 1 (mod n) at k: the far
    ends of the edges (``np.roll(vertices, -1, axis=-2)``, by slicing: several times less
    overhead on the small polygons of the planner's inner loops)."""
    return np.concatenate([vertices[..., 1:, :], vertices[..., :1, :]], axis=-2)


def points_in_polygon(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Strict interior test (crossing number) of points (..., P, 2) against a polygon's vertices.

    vertices: (n, 2) or (..., n, 2). Points on the boundary may go either way; callers that
    care use distances to the boundary as well.
    Returns (..., P) booleans.
    """
    a = vertices
    b = next_vertices(vertices)
    py = points[..., :, None, 0]
    pz = points[..., :, None, 1]
    ay, az = a[..., None, :, 0], a[..., None, :, 1]
    by, bz = b[..., None, :, 0], b[..., None, :, 1]
    straddles = (az > pz) != (bz > pz)
    with np.errstate(divide="ignore", invalid="ignore"):
        y_cross = ay + (pz - az) * (by - ay) / (bz - az)
    crossings = straddles & (py < y_cross)
    return (np.count_nonzero(crossings, axis=-1) % 2) == 1


def segments_cross(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Proper crossing of segment sets: p1, p2 (..., A, 2) against q1, q2 (..., B, 2).

    Returns (..., A, B) booleans, True where the two segments cross at a single interior
    point of both (touching at an end or collinear overlap is not a crossing).
    """

    def orient(o, u, w):
        return (u[..., 0] - o[..., 0]) * (w[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (w[..., 0] - o[..., 0])

    P1, P2 = p1[..., :, None, :], p2[..., :, None, :]
    Q1, Q2 = q1[..., None, :, :], q2[..., None, :, :]
    d1 = orient(Q1, Q2, P1)
    d2 = orient(Q1, Q2, P2)
    d3 = orient(P1, P2, Q1)
    d4 = orient(P1, P2, Q2)
    return (d1 * d2 < 0) & (d3 * d4 < 0)
