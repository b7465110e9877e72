"""How far a path keeps from a support whose position is known only to within some error.

A fitted C-surface, or a support edge of the holder fit, is where the data put it, give or
take its standard error. A path planned exactly on it goes into the true support by however
far the fit is off. So a path keeps to the surface's free side by the part of
``sigmas`` standard errors beyond the penetration a path may have (``PENETRATION``), and at
most half the band between that and how far it may be off the surface it moves on
(``ON_SURFACE``): a true surface within ``sigmas`` standard errors of the fit is then
neither gone into nor left where the band allows, and otherwise both by as little as may
be (Chen & Zelinsky's planner puts paths on the fitted surfaces themselves; they knew
their surfaces to a tenth of a millimetre).

A support edge that no demonstration touched is known only to its CAD tolerance
(``CadUncertainty.feature_sd``), so the supports are grown by that edge's stand-off, each
edge line moved along its outward normal, each vertex the meet of its two moved lines
(least-norm, so nearly collinear neighbours stay finite). Lengths in [m].
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pbd.plan.verify import ON_SURFACE, PENETRATION
from pbd.task.geometry import Polygon, TaskGeometry


def stand_off(position_se: float | None, sigmas: float) -> float:
    """Distance [m] a path keeps to the free side of a surface whose position has standard
    error ``position_se`` [m]: ``sigmas * position_se - PENETRATION``, at least 0 and at most
    ``(ON_SURFACE - PENETRATION) / 2``. 0 where the error is not given (None, inf or nan: such a
    surface is not planned on, :func:`pbd.learn.drift.usable_surface`)."""
    if position_se is None or not np.isfinite(position_se):
        return 0.0
    return float(min(max(sigmas * position_se - PENETRATION, 0.0), 0.5 * (ON_SURFACE - PENETRATION)))


def grown_polygon(poly: Polygon, by: float) -> Polygon:
    """The polygon with every edge line moved ``by`` [m] along its outward normal, each vertex
    the meet of its two moved edge lines (vertex count and order kept, so contacts keep their
    labels)."""
    prev = np.roll(np.arange(poly.n), 1)
    a = np.stack([poly.normals[prev], poly.normals], axis=1)  # (n, 2, 2): rows the two edges' normals
    gap = np.full((poly.n, 2), float(by))  # each line moves by ``by``: n . (v + dv) = o + by
    return Polygon(poly.vertices + np.einsum("nij,nj->ni", np.linalg.pinv(a, rcond=1e-6), gap))


def grown_supports(task: TaskGeometry, by: float) -> TaskGeometry:
    """The task with every support grown by ``by`` [m] (:func:`grown_polygon`); the spindle's
    body and head as they are."""
    supports = tuple(replace(s, polygon=grown_polygon(s.polygon, by)) for s in task.supports)
    return replace(task, supports=supports)
