"""An independent oracle for evaluation: the shortest path on a formation's *true* C-surface
between two configurations, through configurations the true geometry proves free.

Used only to measure how much of the demonstrations' excess length the denoising removed
(ground truth, never an input to the planner). A probabilistic roadmap: points spread about
the demonstrated path, projected onto the true surface, kept where no part penetrates a
support; neighbours joined where the straight line (projected) stays free; Dijkstra.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from pbd.plan.csurface import CSurface
from pbd.task.clearance import max_penetration
from pbd.task.contacts import parse_formation
from pbd.task.geometry import TaskGeometry

FREE_DEPTH = 1e-6  # [m] penetration still counted as touching


def _free(truth: TaskGeometry, q: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Whether configurations q (N, 4) are truly free (penetration at most FREE_DEPTH [m]);
    where: (N,) booleans, only those are tested (the others are False)."""
    if where is None:
        return max_penetration(truth, q) <= FREE_DEPTH
    out = np.zeros(len(q), dtype=bool)
    out[where] = max_penetration(truth, q[where]) <= FREE_DEPTH
    return out


def _edges_free(truth: TaskGeometry, surf: CSurface, a: np.ndarray, b: np.ndarray, checks: int) -> np.ndarray:
    """Whether the straight edges a -> b (projected onto the surface at ``checks`` interior
    points) stay truly free, (M,) booleans."""
    t = np.linspace(0, 1, checks + 2)[1:-1, None, None]
    mid, conv = surf.project((a + t * (b - a)).reshape(-1, 4))
    return _free(truth, mid, conv).reshape(checks, -1).all(axis=0)


def true_shortest(truth: TaskGeometry, state: str, start: np.ndarray, goal: np.ndarray, around: np.ndarray,
                  rng: np.random.Generator, samples: int = 3000, spread: float = 0.01,
                  neighbours: int = 12, checks: int = 6, lazy: bool = True) -> float:
    """Length [m, C-space metric] of the shortest truly free path on the true C-surface from
    start to goal (inf if none is found). around: configurations the search is spread about;
    samples: random configurations spread ``spread`` [m, metric] about them (kept where truly
    free); neighbours: edges tried per node; checks: interior points of an edge that must be
    free.

    lazy: the straight edges are checked only when a shortest path uses them, and the search
    is repeated without those found blocked until a path's edges are all free. That is the
    path checking every edge first (``lazy=False``) finds, since an unchecked edge is never
    longer than it is, at a fraction of the clearance tests.
    """
    contacts = tuple(sorted(parse_formation(state, truth)))
    surf = CSurface(truth, contacts, tuple(c.truth_params(truth) for c in contacts))
    w = truth.metric_weights
    base = np.vstack([start, goal, around])
    seeds = base[rng.integers(0, len(base), samples)]
    cand = seeds + rng.normal(size=seeds.shape) * spread / w
    cand[:, 3] = np.clip(cand[:, 3], 0, truth.head.delta_max)
    pts, ok = surf.project(np.vstack([base, cand]))
    keep = _free(truth, pts, ok)
    keep[:2] = True  # start and goal are the endpoints whatever their clearance
    nodes = pts[keep]
    nodes[0], nodes[1] = surf.project(start)[0][0], surf.project(goal)[0][0]
    n = len(nodes)
    tree = cKDTree(nodes * w)
    k = min(neighbours + 1, n)
    dd, ii = tree.query(nodes * w, k=k)
    src = np.repeat(np.arange(n), k - 1)
    dst = ii[:, 1:].ravel()
    good = np.isfinite(dd[:, 1:].ravel()) & (dst < n)
    a, b = src[good], dst[good]
    keys = np.unique(np.minimum(a, b) * n + np.maximum(a, b))  # sorted: an edge's index by bisection
    pairs = np.column_stack([keys // n, keys % n])
    length = np.maximum(truth.distance(nodes[pairs[:, 0]], nodes[pairs[:, 1]]), 1e-12)
    checked = np.zeros(len(pairs), dtype=bool)
    alive = np.ones(len(pairs), dtype=bool)  # edges not (yet) found blocked
    if not lazy:
        alive = _edges_free(truth, surf, nodes[pairs[:, 0]], nodes[pairs[:, 1]], checks)
        checked[:] = True
    while True:
        p, d = pairs[alive], length[alive]
        g = coo_matrix((np.r_[d, d], (np.r_[p[:, 0], p[:, 1]], np.r_[p[:, 1], p[:, 0]])), shape=(n, n)).tocsr()
        dist, pred = dijkstra(g, directed=False, indices=0, return_predecessors=True)
        if not np.isfinite(dist[1]):
            return float("inf")
        route = [1]
        while route[-1] != 0:
            route.append(int(pred[route[-1]]))
        u, v = np.array(route[1:]), np.array(route[:-1])
        edges = np.searchsorted(keys, np.minimum(u, v) * n + np.maximum(u, v))
        todo = edges[~checked[edges]]
        if not len(todo):
            return float(dist[1])
        checked[todo] = True
        alive[todo[~_edges_free(truth, surf, nodes[pairs[todo, 0]], nodes[pairs[todo, 1]], checks)]] = False
