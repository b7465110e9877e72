"""Primitive contacts, their C-surfaces ``phi(q) = 0`` and contact formations.

A primitive contact is one vertex touching one edge (task-geometry.md):

====  ==========================================  =============================================
type  what touches                                 phi(q) [m]
====  ==========================================  =============================================
VE    part vertex p on support edge {n.x = o}      n . ((y, z) + R (p0 + p)) - o
EV    support vertex x_f on part edge {m.p = w}    m . (R^T (x_f - (y, z)) - p0) - w
====  ==========================================  =============================================

with ``p0 = 0`` for the body and ``p0 = origin - delta * axis`` for the head. Normals are
outward unit normals of the edge, so ``phi`` is a signed distance, positive on the free side.

The same formulas, written with the paper's five parameters ``(b, c, d, e, f)`` (vertex
``(c, d)``, unit normal ``(e, f)``, offset ``b``), are what regression fits: see
:func:`surface_phi` and :func:`surface_gradient`. Truth parameters come from the geometry in
:meth:`PrimitiveContact.truth_params`, never typed in.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from pbd.errors import LabelError
from pbd.task.geometry import PARTS, TaskGeometry, rotation, rotation_derivative
from pbd.task.planar import segment_projection

FREE = "free"
TYPES = ("VE", "EV")
_FEATURE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\.([ve])(0|[1-9][0-9]*)$", re.ASCII)


@dataclass(frozen=True, order=True)
class PrimitiveContact:
    """One vertex on one edge.

    type: "VE" (part vertex on support edge) or "EV" (support vertex on part edge)
    part: "body" or "head"; support: the support's name
    vertex: index of the vertex (part's for VE, support's for EV)
    edge: index of the edge (support's for VE, part's for EV)
    """

    type: str
    part: str
    support: str
    vertex: int
    edge: int

    @property
    def label(self) -> str:
        if self.type == "VE":
            return f"{self.part}.v{self.vertex}/{self.support}.e{self.edge}"
        return f"{self.support}.v{self.vertex}/{self.part}.e{self.edge}"

    def __str__(self) -> str:
        return self.label

    def truth_params(self, task: TaskGeometry) -> dict[str, float]:
        """The C-surface's parameters (b, c, d, e, f) derived from the geometry."""
        sup = task.support(self.support).polygon
        part = task.part_polygon(self.part)
        if self.type == "VE":
            (c, d), (e, f), b = part.vertices[self.vertex], sup.normals[self.edge], sup.offsets[self.edge]
        else:
            (c, d), (e, f), b = sup.vertices[self.vertex], part.normals[self.edge], part.offsets[self.edge]
        return {"b": float(b), "c": float(c), "d": float(d), "e": float(e), "f": float(f)}

    def phi(self, task: TaskGeometry, q: np.ndarray) -> np.ndarray:
        """Signed distance [m] of the contact's vertex from the edge line, for q (..., 4)."""
        return surface_phi(self.type, self.part, self.truth_params(task), q, task)

    def gradient(self, task: TaskGeometry, q: np.ndarray) -> np.ndarray:
        """d phi / d q (..., 4) [m/m, m/m, m/rad, m/m]."""
        return surface_gradient(self.type, self.part, self.truth_params(task), q, task)


def _head_frame_origin(part: str, q: np.ndarray, task: TaskGeometry) -> np.ndarray:
    if part == "head":
        return task.head_offset(q[..., 3])
    return np.zeros(q.shape[:-1] + (2,))


def surface_phi(ctype: str, part: str, params: dict[str, float], q: np.ndarray, task: TaskGeometry) -> np.ndarray:
    """phi(q) [m] of a primitive C-surface given by its five parameters, for q (..., 4)."""
    q = np.asarray(q, dtype=float)
    vert = np.array([params["c"], params["d"]])
    normal = np.array([params["e"], params["f"]])
    r = rotation(q[..., 2])
    p0 = _head_frame_origin(part, q, task)
    if ctype == "VE":
        x = q[..., :2] + np.einsum("...ij,...j->...i", r, p0 + vert)
        return x @ normal - params["b"]
    if ctype == "EV":
        local = np.einsum("...ji,...j->...i", r, vert - q[..., :2]) - p0
        return local @ normal - params["b"]
    raise ValueError(f"unknown contact type {ctype!r}")


def surface_gradient(ctype: str, part: str, params: dict[str, float], q: np.ndarray, task: TaskGeometry) -> np.ndarray:
    """Closed-form d phi / d q (..., 4) of a primitive C-surface given by its parameters."""
    q = np.asarray(q, dtype=float)
    vert = np.array([params["c"], params["d"]])
    normal = np.array([params["e"], params["f"]])
    r = rotation(q[..., 2])
    dr = rotation_derivative(q[..., 2])
    p0 = _head_frame_origin(part, q, task)
    grad = np.zeros(q.shape[:-1] + (4,))
    axis = task.head.axis
    if ctype == "VE":
        grad[..., 0], grad[..., 1] = normal[0], normal[1]
        grad[..., 2] = np.einsum("...ij,...j->...i", dr, p0 + vert) @ normal
        if part == "head":
            grad[..., 3] = -np.einsum("...ij,j->...i", r, axis) @ normal
        return grad
    if ctype == "EV":
        rm = np.einsum("...ij,j->...i", r, normal)
        grad[..., :2] = -rm
        grad[..., 2] = np.einsum("...i,...i->...", np.einsum("...ij,j->...i", dr, normal), vert - q[..., :2])
        if part == "head":
            grad[..., 3] = normal @ axis
        return grad
    raise ValueError(f"unknown contact type {ctype!r}")


# --- labels ---------------------------------------------------------------------------------


def _feature(text: str, label: str) -> tuple[str, str, int]:
    m = _FEATURE.match(text)
    if not m:
        raise LabelError(label, f"'{text}' is not '<part>.v<i>' or '<part>.e<k>' (i, k without leading zeros)")
    return m.group(1), m.group(2), int(m.group(3))


def _parsed_once(task: TaskGeometry, kind: str, label: str, parse):
    """``parse(label, task)``, remembered in ``task.parsed_labels`` under (kind, label); a
    label that does not parse raises every time and is not remembered."""
    key = (kind, label)
    hit = task.parsed_labels.get(key)
    if hit is None:
        hit = task.parsed_labels[key] = parse(label, task)
    return hit


def parse_contact(label: str, task: TaskGeometry) -> PrimitiveContact:
    """Parse ``<part>.v<i>/<part>.e<k>`` and check that the features exist in the task (once
    per label and task: ``TaskGeometry.parsed_labels``)."""
    return _parsed_once(task, "contact", label, _parse_contact)


def _parse_contact(label: str, task: TaskGeometry) -> PrimitiveContact:
    if label.count("/") != 1:
        raise LabelError(label, "a primitive contact is '<vertex>/<edge>', e.g. body.v0/bottom.e4")
    vtext, etext = label.split("/")
    vowner, vkind, vi = _feature(vtext, label)
    eowner, ekind, ek = _feature(etext, label)
    if vkind != "v" or ekind != "e":
        raise LabelError(label, "the vertex comes first, then the edge it touches")
    supports = task.support_names
    for owner in (vowner, eowner):
        if owner not in PARTS and owner not in supports:
            raise LabelError(label, f"no part or support named '{owner}' (task has {', '.join(PARTS + supports)})")
    if vowner in PARTS and eowner in supports:
        contact = PrimitiveContact("VE", vowner, eowner, vi, ek)
        vpoly, epoly = task.part_polygon(vowner), task.support(eowner).polygon
    elif vowner in supports and eowner in PARTS:
        contact = PrimitiveContact("EV", eowner, vowner, vi, ek)
        vpoly, epoly = task.support(vowner).polygon, task.part_polygon(eowner)
    else:
        raise LabelError(label, "a contact joins a part (body/head) and a support")
    if vi >= vpoly.n:
        raise LabelError(label, f"'{vowner}' has no vertex {vi} (it has v0..v{vpoly.n - 1})")
    if ek >= epoly.n:
        raise LabelError(label, f"'{eowner}' has no edge {ek} (it has e0..e{epoly.n - 1})")
    return contact


def formation_label(contacts) -> str:
    """Canonical formation label: primitive labels sorted as strings, joined with '+'."""
    labels = sorted({c.label if isinstance(c, PrimitiveContact) else str(c) for c in contacts})
    return "+".join(labels) if labels else FREE


def parse_formation(label: str, task: TaskGeometry) -> frozenset[PrimitiveContact]:
    """The primitive set of a formation label; 'free' is the empty set (once per label and
    task: ``TaskGeometry.parsed_labels``)."""
    return _parsed_once(task, "formation", label, _parse_formation)


def _parse_formation(label: str, task: TaskGeometry) -> frozenset[PrimitiveContact]:
    label = label.strip()
    if label == FREE:
        return frozenset()
    if not label:
        raise LabelError(label, "empty formation (use 'free' for no contact)")
    parts = label.split("+")
    contacts = [parse_contact(p, task) for p in parts]
    if len(set(contacts)) != len(contacts):
        raise LabelError(label, "a primitive contact is listed twice")
    return frozenset(contacts)


def is_boundary(b: frozenset, a: frozenset) -> bool:
    """Formation B is a boundary of A when B's primitive set strictly contains A's."""
    return a < b


# --- the catalogue of every primitive contact the task allows -------------------------------


class ContactCatalogue:
    """Every primitive contact of a task, with vectorised distances and formations.

    The order is fixed: VE body, VE head, EV body, EV head; within each, by support, then
    vertex, then edge.
    """

    def __init__(self, task: TaskGeometry):
        self.task = task
        contacts = []
        for part in PARTS:
            pv = task.part_polygon(part).n
            for s in task.supports:
                contacts += [PrimitiveContact("VE", part, s.name, i, k) for i in range(pv) for k in range(s.polygon.n)]
        for part in PARTS:
            pe = task.part_polygon(part).n
            for s in task.supports:
                contacts += [PrimitiveContact("EV", part, s.name, i, k) for i in range(s.polygon.n) for k in range(pe)]
        self.contacts: tuple[PrimitiveContact, ...] = tuple(contacts)
        self.index = {c: i for i, c in enumerate(self.contacts)}

    def __len__(self) -> int:
        return len(self.contacts)

    @cached_property
    def labels(self) -> np.ndarray:
        return np.array([c.label for c in self.contacts], dtype=object)

    def segment_distances(self, q: np.ndarray) -> np.ndarray:
        """Distance [m] from each contact's vertex to its edge *segment*, (..., n_contacts).

        Computed in the task frame for VE and in the part's frame for EV (the same distance,
        since the maps are rigid).
        """
        q = np.asarray(q, dtype=float)
        blocks = []
        for part in PARTS:
            verts = self.task.part_vertices(q, part)
            for s in self.task.supports:
                poly = s.polygon
                _, dist = segment_projection(verts, poly.edge_starts, poly.edge_ends)
                blocks.append(dist.reshape(q.shape[:-1] + (-1,)))
        for part in PARTS:
            poly = self.task.part_polygon(part)
            for s in self.task.supports:
                local = self.task.to_part(q, part, s.polygon.vertices)
                _, dist = segment_projection(local, poly.edge_starts, poly.edge_ends)
                blocks.append(dist.reshape(q.shape[:-1] + (-1,)))
        return np.concatenate(blocks, axis=-1)

    def active(self, q: np.ndarray, tolerance: float | None = None) -> np.ndarray:
        """Boolean (..., n_contacts): the vertex lies within ``tolerance`` [m] of the edge segment."""
        tol = self.task.contact_tolerance if tolerance is None else tolerance
        return self.segment_distances(q) <= tol

    def formations(self, q: np.ndarray, tolerance: float | None = None) -> list[str]:
        """Canonical formation label of each configuration in q (N, 4)."""
        act = self.active(np.atleast_2d(q), tolerance)
        labels = self.labels
        return [formation_label(labels[row]) for row in act]

    def formation(self, q: np.ndarray, tolerance: float | None = None) -> str:
        return self.formations(np.asarray(q)[None, :], tolerance)[0]


def assembled_formation(task: TaskGeometry) -> frozenset[PrimitiveContact]:
    """The assembled state: the body's base-edge vertices on its seat's rebate floor and the
    head's top-edge vertices on its seat's rebate floor (the top rebate's ceiling)."""
    out = []
    for part, edge, seat in (("body", task.body.base_edge, task.body.seat),
                             ("head", task.head.top_edge, task.head.seat)):
        sup = task.support(seat)
        if sup.rebate_floor is None:
            raise LabelError(seat, f"support '{seat}' seats the {part} but has no rebate_floor in the task config")
        n = task.part_polygon(part).n
        out += [PrimitiveContact("VE", part, seat, v, sup.rebate_floor) for v in (edge, (edge + 1) % n)]
    return frozenset(out)
