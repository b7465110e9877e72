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
from pbd.task.clearance import clearance
from pbd.task.contacts import parse_formation
from pbd.task.geometry import TaskGeometry

FREE_DEPTH = 1e-6  # [m] penetration still counted as touching


def _free(truth: TaskGeometry, q: np.ndarray) -> np.ndarray:
    return clearance(truth, q).max_depth <= FREE_DEPTH


def true_shortest(truth: TaskGeometry, state: str, start: np.ndarray, goal: np.ndarray, around: np.ndarray,
                  rng: np.random.Generator, samples: int = 3000, spread: float = 0.01,
                  neighbours: int = 12, checks: int = 6) -> float:
    """Length [m, C-space metric] of the shortest truly free path on the true C-surface from
    start to goal (inf if none is found). around: configurations the search is spread about."""
    contacts = tuple(sorted(parse_formation(state, truth)))
    surf = CSurface(truth, contacts, tuple(c.truth_params(truth) for c in contacts))
    w = truth.metric_weights
    base = np.vstack([start, goal, around])
    seeds = base[rng.integers(0, len(base), samples)]
    cand = seeds + rng.normal(size=seeds.shape) * spread / w
    cand[:, 3] = np.clip(cand[:, 3], 0, truth.head.delta_max)
    pts, ok = surf.project(np.vstack([base, cand]))
    keep = ok & _free(truth, pts)
    keep[:2] = True  # start and goal are the endpoints whatever their clearance
    nodes = pts[keep]
    nodes[0], nodes[1] = surf.project(start)[0][0], surf.project(goal)[0][0]
    tree = cKDTree(nodes * w)
    k = min(neighbours + 1, len(nodes))
    dd, ii = tree.query(nodes * w, k=k)
    src = np.repeat(np.arange(len(nodes)), k - 1)
    dst = ii[:, 1:].ravel()
    good = np.isfinite(dd[:, 1:].ravel()) & (dst < len(nodes))
    pairs = np.unique(np.sort(np.column_stack([src[good], dst[good]]), axis=1), axis=0)
    ok = np.ones(len(pairs), dtype=bool)
    for t in np.linspace(0, 1, checks + 2)[1:-1]:
        mid, conv = surf.project(nodes[pairs[:, 0]] + t * (nodes[pairs[:, 1]] - nodes[pairs[:, 0]]))
        ok &= conv & _free(truth, mid)
    pairs = pairs[ok]
    d = np.maximum(truth.distance(nodes[pairs[:, 0]], nodes[pairs[:, 1]]), 1e-12)
    g = coo_matrix((np.r_[d, d], (np.r_[pairs[:, 0], pairs[:, 1]], np.r_[pairs[:, 1], pairs[:, 0]])),
                   shape=(len(nodes), len(nodes))).tocsr()
    return float(dijkstra(g, directed=False, indices=0)[1])
