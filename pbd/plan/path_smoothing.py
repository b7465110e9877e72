"""Path smoothing before IK: a C-space command polyline becomes smooth, evenly spaced waypoints.

A plan's command is a polyline (n, 4) in (y [m], z [m], theta [rad], delta [m]); its corners
would force the arm to stop at each (infinite curvature). :func:`resample_path` subdivides it
in the task's C-space metric (a distance [m] with theta weighted, ``TaskGeometry.metric_weights``)
keeping every vertex; :func:`smooth_path` rounds the corners with a parametric smoothing spline
(FITPACK via scipy.interpolate.splprep, Dierckx's algorithm) kept within a tolerance [m] of the
polyline; :func:`path_deviation` measures how far points are from a polyline (task-plane
distance [m], |theta| difference [rad]) with a k-d tree (scipy.spatial.cKDTree) over it densely
resampled. The tracker-noise smoothing of demonstrated paths is :mod:`pbd.plan.smoothing`.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

log = logging.getLogger(__name__)


def resample_path(path: np.ndarray, spacing: float, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Subdivide a polyline (n, 4) so that no step exceeds spacing [m] in the metric
    sqrt(sum(weights^2 * dq^2)); every original vertex is kept, repeated points dropped.
    Returns (points (m, 4), cumulative arc length s (m,) [m])."""
    path = np.asarray(path, dtype=float)
    d = np.diff(path, axis=0)
    L = np.sqrt(((d * weights) ** 2).sum(axis=1))
    keep = L > 1e-12
    d, L, starts = d[keep], L[keep], path[:-1][keep]
    if len(L) == 0:
        return path[:1].copy(), np.zeros(1)
    n = np.maximum(np.ceil(L / spacing).astype(int), 1)
    seg = np.repeat(np.arange(len(L)), n)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 1) / np.repeat(n, n)
    pts = np.vstack([starts[:1], starts[seg] + frac[:, None] * d[seg]])
    s = np.concatenate([[0.0], np.cumsum(np.repeat(L / n, n))])
    return pts, s


def smooth_path(path: np.ndarray, tolerance: float, spacing: float, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A smooth path within tolerance [m] (C-space metric) of the polyline (n, 4), sampled at
    most spacing [m] apart -> (points (m, 4), arc length s (m,) [m]).

    A polyline's corners would force the arm to stop at each (infinite curvature); a parametric
    smoothing spline (FITPACK via scipy.interpolate.splprep) rounds them. Its smoothing factor
    starts at what the tolerance allows and is cut by 4 until the largest deviation from the
    polyline is within tolerance. The end points are kept exactly (heavy weights, then snapped).
    """
    from scipy.interpolate import splev, splprep

    dense, s = resample_path(path, min(spacing, tolerance), weights)
    if len(dense) < 4:
        return dense, s
    W = dense * weights
    w = np.ones(len(s))
    w[[0, -1]] = 1e3
    budget = len(s) * (0.3 * tolerance) ** 2
    for _ in range(8):
        tck, _ = splprep(W.T, u=s, w=w, s=budget, k=3, quiet=2)
        n = max(int(np.ceil(s[-1] / spacing)), 1) * 2 + 1
        fine = np.array(splev(np.linspace(0.0, s[-1], n), tck)).T / weights
        fine[0], fine[-1] = dense[0], dense[-1]
        dpos, dang = path_deviation(dense, fine, weights, resolution=tolerance / 10)
        metric = np.hypot(dpos, weights[2] * dang)
        if metric.max() <= tolerance:
            break
        budget /= 4.0
    else:
        log.warning("path smoothing: deviation %.3g m above the tolerance; using the polyline", metric.max())
        return dense, s
    # Waypoints on the spline itself, evenly spaced in arc length (a polyline through the fine
    # samples would bring back small corners, which show as joint-path curvature).
    u = np.linspace(0.0, s[-1], n)
    arc = np.concatenate([[0.0], np.cumsum(np.sqrt(((np.diff(fine, axis=0) * weights) ** 2).sum(axis=1)))])
    m = max(int(np.ceil(arc[-1] / spacing)), 1) + 1
    pts = np.array(splev(np.interp(np.linspace(0.0, arc[-1], m), arc, u), tck)).T / weights
    pts[0], pts[-1] = dense[0], dense[-1]
    s2 = np.concatenate([[0.0], np.cumsum(np.sqrt(((np.diff(pts, axis=0) * weights) ** 2).sum(axis=1)))])
    return pts, s2


def path_deviation(reference: np.ndarray, points: np.ndarray, weights: np.ndarray,
                   resolution: float = 2e-5) -> tuple[np.ndarray, np.ndarray]:
    """For each of points (m, 4): distance in the task plane [m] and |theta| difference [rad]
    to the nearest point (C-space metric) of the polyline `reference` (n, 4), the polyline
    resampled at `resolution` [m] for the search (so the figures are exact to about that)."""
    dense, _ = resample_path(reference, resolution, weights)
    tree = cKDTree(dense * weights)
    _, idx = tree.query(points * weights)
    near = dense[idx]
    return np.hypot(points[:, 0] - near[:, 0], points[:, 1] - near[:, 1]), np.abs(points[:, 2] - near[:, 2])
