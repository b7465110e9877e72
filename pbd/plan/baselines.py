"""Baselines that the roadmap denoising is compared with, on the same segments.

- ``raw``: the demonstrated path as it is;
- ``kaiser_dillmann``: Kaiser & Dillmann's clean-up: drop ineffective actions (motions
  shorter than a threshold from the last kept point) and cut loops (where the path comes
  back within a threshold of where it has been, the part in between goes);
- ``straight_line``: the straight line in C-space between the segment's via-points;
- ``most_consistent``: of the demonstrations of the same state between the same neighbour
  states, the one closest on average to the others (in the spirit of Tso & Liu).

Paths are (N, 4) arrays of configurations; distances use the task's C-space metric.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pbd.task.geometry import TaskGeometry


def raw(path: np.ndarray) -> np.ndarray:
    return np.asarray(path, dtype=float).copy()


def drop_ineffective(path: np.ndarray, task: TaskGeometry, threshold: float) -> np.ndarray:
    """Keep a point only once it is at least ``threshold`` [m] from the last kept one (the
    end point is always kept)."""
    path = np.asarray(path, dtype=float)
    if len(path) < 3:
        return path.copy()
    keep = [0]
    for i in range(1, len(path) - 1):
        if task.distance(path[i], path[keep[-1]]) >= threshold:
            keep.append(i)
    keep.append(len(path) - 1)
    return path[keep]


def remove_loops(path: np.ndarray, task: TaskGeometry, radius: float, min_gap: int = 3) -> np.ndarray:
    """Cut every loop: where a later point comes within ``radius`` [m] of an earlier one
    (at least ``min_gap`` points before), the points in between are removed. Uses a k-d tree
    in the metric-scaled space, not all pairs."""
    path = np.asarray(path, dtype=float)
    if len(path) < min_gap + 2:
        return path.copy()
    scaled = path * task.metric_weights
    tree = cKDTree(scaled)
    out = []
    i = 0
    n = len(path)
    while i < n:
        out.append(i)
        # the furthest later point that returns to within radius of point i: jump there
        near = tree.query_ball_point(scaled[i], radius)
        later = [j for j in near if j >= i + min_gap]
        i = max(later) if later else i + 1
        if later and i == out[-1]:
            i += 1
    return path[out]


def kaiser_dillmann(path: np.ndarray, task: TaskGeometry, threshold: float, radius: float) -> np.ndarray:
    return drop_ineffective(remove_loops(path, task, radius), task, threshold)


def straight_line(start: np.ndarray, goal: np.ndarray, task: TaskGeometry, step: float = 1e-3) -> np.ndarray:
    """Points every ``step`` [m] (C-space metric) on the straight line from start to goal."""
    start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
    n = max(2, int(np.ceil(float(task.distance(start, goal)) / step)) + 1)
    s = np.linspace(0.0, 1.0, n)[:, None]
    return start + s * (goal - start)


def resample(path: np.ndarray, task: TaskGeometry, n: int) -> np.ndarray:
    """n points equally spaced along a path's arc length (C-space metric)."""
    path = np.asarray(path, dtype=float)
    if len(path) == 1:
        return np.repeat(path, n, axis=0)
    seg = task.distance(path[1:], path[:-1])
    arc = np.r_[0.0, np.cumsum(seg)]
    if arc[-1] <= 0:
        return np.repeat(path[:1], n, axis=0)
    t = np.linspace(0.0, arc[-1], n)
    return np.column_stack([np.interp(t, arc, path[:, j]) for j in range(path.shape[1])])


def most_consistent(paths: list[np.ndarray], task: TaskGeometry, n: int = 50) -> int:
    """Index of the path with the least mean distance to the others (after arc-length
    resampling to n points)."""
    if len(paths) == 1:
        return 0
    res = np.stack([resample(p, task, n) for p in paths])  # (P, n, 4)
    diff = (res[:, None] - res[None, :]) * task.metric_weights
    d = np.linalg.norm(diff, axis=-1).mean(axis=-1)  # (P, P)
    return int(np.argmin(d.sum(axis=1)))
