"""Evaluation against ground truth (synthetic data only; never an input to a decision)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pbd.io.demo import Demonstration
from pbd.task.geometry import Body, Head, Polygon, TaskGeometry


def truth_task(task: TaskGeometry, demo: Demonstration) -> TaskGeometry | None:
    """The task with the polygons of the demonstration's sidecar ``truth.geometry`` (None if absent)."""
    geo = demo.truth_geometry
    if not geo:
        return None
    return with_polygons(task, geo)


def with_polygons(task: TaskGeometry, geo: dict) -> TaskGeometry:
    """The task with the polygons of a ``truth.geometry``-shaped dict (formats.md): supports by
    name, body, head with its origin, axis and delta_max. Every support of the task and no
    other must be given (ValueError naming both lists): a support left out is not where its CAD
    puts it just because a file does not say where it is."""
    polys = {s["name"]: np.asarray(s["polygon"], dtype=float) for s in geo["supports"]}
    given, names = sorted(s["name"] for s in geo["supports"]), sorted(s.name for s in task.supports)
    if given != names:
        raise ValueError(f"its supports are {given}, the task's {names}")
    supports = tuple(replace(s, polygon=Polygon(polys[s.name])) for s in task.supports)
    body = Body(Polygon(np.asarray(geo["body"]["polygon"], dtype=float)), task.body.base_edge, task.body.seat)
    h = geo["head"]
    head = Head(Polygon(np.asarray(h["polygon"], dtype=float)), np.asarray(h["origin"], dtype=float),
                np.asarray(h["axis"], dtype=float), float(h["delta_max"]), task.head.top_edge, task.head.seat)
    return replace(task, supports=supports, body=body, head=head)


def parameter_errors(x: np.ndarray, truth: dict[str, float]) -> tuple[float, float, float]:
    """Vertex error [m], normal error [rad] and offset error [m] of a fit (c, d, alpha, b)."""
    vertex = float(np.hypot(x[0] - truth["c"], x[1] - truth["d"]))
    n = np.array([np.cos(x[2]), np.sin(x[2])])
    angle = float(np.arccos(np.clip(n @ np.array([truth["e"], truth["f"]]), -1.0, 1.0)))
    return vertex, angle, float(abs(x[3] - truth["b"]))


def rigid_placement(cad: np.ndarray, true: np.ndarray, about: np.ndarray) -> np.ndarray:
    """(ty [m], tz [m], a [rad]) that best carries CAD points (m, 2) onto true ones (least
    squares, 2-D Kabsch), as the holder fit's placement: ``about + R(a) (x - about) + t``."""
    a_c, b_c = cad - cad.mean(axis=0), true - true.mean(axis=0)
    angle = float(np.arctan2(np.sum(a_c[:, 0] * b_c[:, 1] - a_c[:, 1] * b_c[:, 0]), np.sum(a_c * b_c)))
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    t = true.mean(axis=0) - about - (cad.mean(axis=0) - about) @ rot.T
    return np.array([t[0], t[1], angle])
