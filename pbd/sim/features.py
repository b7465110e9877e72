"""Task features the demonstration strategies are written against.

A person thinks of the holder as two rebates and the faces around them, not as numbers;
the simulator's strategies do the same. Everything here is derived from the geometry, so
another holder in config yields valid demonstrations without code changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scipy.optimize import brentq

from pbd.errors import ConfigError
from pbd.task.geometry import TaskGeometry, rotation


@dataclass(frozen=True)
class Rebate:
    """A rebate: its floor edge's extent in y [m], the floor's z [m] and the face level [m]
    at its mouth (the ends of the walls away from the floor)."""

    support: str
    floor_edge: int
    y_lo: float
    y_hi: float
    z_floor: float
    z_face: float

    @property
    def centre(self) -> float:
        return 0.5 * (self.y_lo + self.y_hi)

    @property
    def width(self) -> float:
        return self.y_hi - self.y_lo


def _rebate(task: TaskGeometry, support_name: str, facing: float) -> Rebate:
    sup = task.support(support_name)
    poly = sup.polygon
    k = sup.rebate_floor
    if k is None:
        raise ConfigError(f"{task.source}: support '{support_name}' needs rebate_floor")
    if not np.allclose(poly.normals[k], [0.0, facing], atol=1e-9):
        raise ConfigError(f"{task.source}: the simulator needs the '{support_name}' rebate floor horizontal, "
                          f"facing {'up' if facing > 0 else 'down'}")
    a, b = poly.edge_starts[k], poly.edge_ends[k]
    n = poly.n
    wall_a_start = poly.vertices[(k - 1) % n]  # far end of the wall before the floor
    wall_b_end = poly.vertices[(k + 2) % n]  # far end of the wall after the floor
    z_face = facing * min(facing * wall_a_start[1], facing * wall_b_end[1])
    return Rebate(support_name, k, float(min(a[0], b[0])), float(max(a[0], b[0])), float(a[1]), float(z_face))


@dataclass(frozen=True)
class Features:
    """What the strategies need to know about the task.

    seat: the rebate receiving the body base; cap: the rebate receiving the head
    q_assembled: the assembled configuration (upright, centred in the overlap of what both
    rebates allow)
    extended: spindle length from base to head top with delta = 0 [m]
    holder_y: y extent of all supports [m]
    y_range: the body-origin y [m] over which the spindle is seated in q_assembled's attitude
    (upright: the body within the seat and the head within the cap)
    lean: 0 when seated upright; where it cannot stand upright seated (rebates offset by more
    than the spindle's room in them), the sign of the seated tilt (+1: the head to the left):
    q_assembled is then tilted, on the three contacts of :func:`tilted_seat`
    """

    task: TaskGeometry
    seat: Rebate
    cap: Rebate
    q_assembled: np.ndarray
    extended: float
    holder_y: tuple[float, float]
    y_range: tuple[float, float] = (0.0, 0.0)
    lean: float = 0.0

    @property
    def gap(self) -> float:
        """Free height between the faces around the rebates [m]."""
        return self.cap.z_face - self.seat.z_face

    def spindle_vertices(self, q: np.ndarray) -> np.ndarray:
        """All spindle vertices (body then head) in the task plane, (..., 8, 2)."""
        return np.concatenate([self.task.part_vertices(q, "body"), self.task.part_vertices(q, "head")], axis=-2)

    def vertical_extent(self, theta: float, delta: float = 0.0) -> tuple[float, float]:
        """Lowest and highest z of the spindle [m] relative to the body origin at tilt theta."""
        v = self.spindle_vertices(np.array([0.0, 0.0, theta, delta]))
        return float(v[:, 1].min()), float(v[:, 1].max())

    def base_low_offset(self, theta: float) -> np.ndarray:
        """Body-origin-relative position [m] of the lowest base vertex at tilt theta."""
        body = self.task.body
        edge = body.base_edge
        verts = body.polygon.vertices[[edge, (edge + 1) % body.polygon.n]] @ rotation(theta).T
        return verts[np.argmin(verts[:, 1])]

    def head_top_offset(self, theta: float, delta: float) -> np.ndarray:
        """Body-origin-relative position [m] of the middle of the head's top edge."""
        head = self.task.head
        e = head.top_edge
        mid = 0.5 * (head.polygon.vertices[e] + head.polygon.vertices[(e + 1) % head.polygon.n])
        return rotation(theta) @ (head.origin - delta * head.axis + mid)

    def entry_tilt(self, margin: float = 0.012) -> float:
        """Smallest tilt [rad] at which the extended spindle fits the gap with a margin [m]."""
        for theta in np.arange(0.05, 1.4, 0.01):
            lo, hi = self.vertical_extent(theta)
            if hi - lo <= self.gap - margin:
                return float(theta)
        raise ConfigError(f"{self.task.source}: the spindle does not fit between the supports at any tilt")


def task_features(task: TaskGeometry) -> Features:
    """Derive the strategy features of a task, checking that the simulator can handle it."""
    body, head = task.body, task.head
    if not np.allclose(head.axis, [0.0, 1.0], atol=1e-9):
        raise ConfigError(f"{task.source}: the simulator needs the head axis along the body's v axis, (0, 1)")
    seat, cap = _rebate(task, body.seat, +1.0), _rebate(task, head.seat, -1.0)
    bv = body.polygon.vertices
    base = bv[[body.base_edge, (body.base_edge + 1) % len(bv)]]
    if abs(base[0, 1] - base[1, 1]) > 1e-9:
        raise ConfigError(f"{task.source}: the body's base edge must be perpendicular to its axis")
    hv = head.polygon.vertices
    top = hv[[head.top_edge, (head.top_edge + 1) % len(hv)]]
    if abs(top[0, 1] - top[1, 1]) > 1e-9:
        raise ConfigError(f"{task.source}: the head's top edge must be perpendicular to its axis")
    # upright: y such that the body fits the seat and the head fits the cap
    lo = max(seat.y_lo - bv[:, 0].min(), cap.y_lo - hv[:, 0].min())
    hi = min(seat.y_hi - bv[:, 0].max(), cap.y_hi - hv[:, 0].max())
    extended = float(head.origin[1] + top[0, 1] - base[0, 1])
    ys = np.concatenate([s.polygon.vertices[:, 0] for s in task.supports])
    if hi - lo < 1e-3 and abs(seat.centre - cap.centre) > 1e-9:
        # the rebates are offset by more than the spindle's room in them: seated tilted
        q_t, lean = tilted_seat(task, seat, cap)
        return Features(task, seat, cap, q_t, extended, (float(ys.min()), float(ys.max())),
                        (float(q_t[0]), float(q_t[0])), lean)
    if hi - lo < 1e-3:
        raise ConfigError(f"{task.source}: no upright assembled configuration: the rebates leave "
                          f"{1000 * (hi - lo):.1f} mm of common room for body and head")
    z = seat.z_floor - base[0, 1]
    delta = z + head.origin[1] + top[0, 1] - cap.z_floor
    if not 0.0 < delta < head.delta_max:
        raise ConfigError(f"{task.source}: assembled head compression {delta * 1000:.1f} mm is outside "
                          f"(0, {head.delta_max * 1000:.1f}) mm: the spindle does not fit the rebates")
    q_a = np.array([0.5 * (lo + hi), z, 0.0, delta])
    return Features(task, seat, cap, q_a, extended, (float(ys.min()), float(ys.max())), (float(lo), float(hi)))


def tilted_seat(task: TaskGeometry, seat: Rebate, cap: Rebate) -> tuple[np.ndarray, float]:
    """The seated configuration of a spindle that cannot stand upright in both rebates, and the
    sign of its tilt (+1: the head to the left, towards a cap left of the seat).

    Three contacts hold it: the base corner on the side it leans to on the seat floor, the head's
    top corner on the other side on the cap's ceiling (the head's spring pushes it there), and
    the cap's mouth corner on that other side against the head's side (the hand, pushing the
    spindle towards upright, brings it there), e.g. ``body.v0/bottom.e4+head.v2/top.e2+
    top.v4/head.e1``. Of that one-parameter family, the base is put with equal room to both seat
    walls. Raises ConfigError when there is none (no root, a penetration, another formation).
    """
    from pbd.task.clearance import clearance
    from pbd.task.contacts import ContactCatalogue, PrimitiveContact, formation_label

    body, head = task.body, task.head
    lean = 1.0 if cap.centre < seat.centre else -1.0
    bv, hv = body.polygon.vertices, head.polygon.vertices
    base = [body.base_edge, (body.base_edge + 1) % len(bv)]
    low = base[int(np.argmax(-lean * bv[base, 0]))]
    tops = [head.top_edge, (head.top_edge + 1) % len(hv)]
    high = tops[int(np.argmax(lean * hv[tops, 0]))]
    cpoly = task.support(cap.support).polygon
    k = cap.floor_edge
    mouths = [(k - 1) % cpoly.n, (k + 2) % cpoly.n]
    corner = mouths[int(np.argmax(lean * cpoly.vertices[mouths, 0]))]
    side = int(np.argmax(lean * head.polygon.normals[:, 0]))
    c_side = PrimitiveContact("EV", "head", cap.support, corner, side)
    width = float(np.ptp(bv[base, 0]))
    depth = seat.z_face - seat.z_floor

    def config(theta: float, y_low: float) -> np.ndarray:
        o = np.array([y_low, seat.z_floor]) - rotation(theta) @ bv[low]
        r = rotation(theta)
        delta = (o[1] + (r @ (head.origin + hv[high]))[1] - cap.z_floor) / (r @ head.axis)[1]
        return np.array([o[0], o[1], theta, delta])

    theta = 0.0
    for _ in range(4):
        y_low = seat.centre + lean * 0.5 * (depth * np.tan(abs(theta)) - width * np.cos(theta))
        f = lambda th: float(c_side.phi(task, config(th, y_low)))  # noqa: E731
        ends = (lean * 1e-6, lean * 0.5)
        if not f(ends[0]) < 0 < f(ends[1]):
            raise ConfigError(f"{task.source}: no seated configuration: the spindle neither stands upright in both "
                              f"rebates nor leans into them on three contacts")
        theta = brentq(f, *ends, xtol=1e-15, rtol=1e-15)
    q = config(theta, y_low)
    held = frozenset({PrimitiveContact("VE", "body", seat.support, low, seat.floor_edge),
                      PrimitiveContact("VE", "head", cap.support, high, cap.floor_edge), c_side})
    found = ContactCatalogue(task).formation(q, 1e-6)
    if not 0.0 < q[3] < head.delta_max or clearance(task, q).max_depth.max() > 1e-9 or found != formation_label(held):
        raise ConfigError(f"{task.source}: the tilted seated configuration {q} is not valid (formation {found}, "
                          f"head compression {1000 * q[3]:.1f} mm)")
    return q, lean
