"""The seating press: where past the seated pose the arm commands the spindle at the end of the
assembly, so that its compliance presses the spindle home on a holder mounted off its model.

Method. A commanded pose exactly on the seated configuration seats the spindle only on a holder
that is exactly where it was modelled: on one mounted a little off, the arm's spring pushes only
where a support is in the way, and a contact on the other side stays open. An
impedance-controlled arm seats a part by commanding it past the seat and letting the supports
stop it (Hogan). How far past, and in which direction, follows from the contact model the
verification runs (:mod:`pbd.sim.quasistatic`: least elastic energy without penetration),
linearised at the seated configuration q0 (:class:`LinearSeat`):

- the goal's m contacts, gradients G = d phi / d q (m, 4)
  (:meth:`pbd.task.contacts.PrimitiveContact.gradient`); the arm's spring K = diag(k_t, k_t, k_r)
  [N/m, N/m, N*m/rad] and the head spring k_h [N/m], pushing the head out from its preload;
- a holder placed p = (dy, dz, angle) from its model (turned about the seat rebate floor's
  centre, as pbd verify places it) opens the contacts by o = J p at q0 (J, (m, 3), from the moved
  supports' closed-form geometry, :func:`placement_sensitivity`);
- commanding q0 + (d, 0) leaves the gaps g = W lambda + e >= 0 with forces lambda >= 0 [N] and
  g . lambda = 0, W = G K^-1 G^T the contacts' compliance [m/N],
  e = phi(q0) + J p + G (d, -preload - delta0):
  a linear complementarity problem of m contacts and the head's two stroke stops, solved exactly
  by trying every set of touching rows (m is a handful), vectorised over candidates and
  placements.

The press is the offset d of the widest margin over the placement tolerance that leaves the
spindle on its seat on the holder as modelled (it moves at most ``SEAT_DRIFT`` along the seat,
in directions that open or close no goal contact: where the goal has fewer contacts than the
spindle has freedoms, e.g. three with the head's, an offset along the seated poses would
otherwise slide or turn it to another; moving into the seat, from a plan end a little off it,
is what a press is for): at each placement of a 3 x 3 x 3 grid over the tolerance box (its corners, edges, faces and centre), every goal
contact within the seat rule's ``seat_gap`` of touching, every support (the sum of its
contacts' forces) under the jam limit; the margin [N] is the least, over the placements, of the
jam limit less the largest support force and of k_t times what the seat rule still allows of the
largest gap. It is at most k_t seat_gap (every contact touching at every placement): among such
presses, the shortest. The grid is not every placement (the response is piecewise linear, not
convex); the tests run the nonlinear model at the tolerance's corners. The search is a grid
over offsets within three times the tolerance (in the task's metric), refined twice around its
best; among offsets within ``MARGIN_SLACK`` of the best margin, the shortest. A negative margin (the tolerance is wider than the arm's stiffness and the jam
limit allow) is warned about and reported: the press is then the least bad.

Units: metres, radians, newtons; forces in the contacts' normal directions.

Sources: N. Hogan, "Impedance control: an approach to manipulation", ASME J. Dyn. Syst. Meas.
Control 107 (1985); the contacts' C-surfaces as in Chen & Zelinsky, "Programing by
Demonstration: Coping with Suboptimal Teaching Actions"; the linear complementarity problem of
frictionless contact as in K. G. Murty, "Linear Complementarity, Linear and Nonlinear
Programming" (1988), ch. 1.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

import numpy as np
from pbd.errors import SeatingError
from pbd.task.contacts import PrimitiveContact, parse_formation
from pbd.task.geometry import TaskGeometry, rotation
from pbd.verify.holder import seat_floor_centre

log = logging.getLogger(__name__)

#: [N] the shortest press may give up this much of the widest margin
MARGIN_SLACK = 0.01

#: [m] (task metric) how far the press may move the spindle along its seat on the holder as
#: modelled: a press presses; it does not slide or turn the spindle to another seated pose
SEAT_DRIFT = 1e-4

#: placements per side of the tolerance box the press is judged over
SEAT_GRID = 3

#: d R(angle) / d angle at 0: a quarter turn
_QUARTER = rotation(np.pi / 2)


@dataclass(frozen=True)
class Seating:
    """How the arm seats the spindle: translation [N/m], rotation [N*m/rad], the arm's Cartesian
    stiffness in the task plane; spring [N/m] and preload [m], the head spring's; force_limit [N],
    a support force beyond it is a jam; seat_gap [m], the largest gap of a seated contact
    (pbd.verify.trial.SeatRule's); tolerance (dy [m], dz [m], angle [rad]), the holder placement
    error the press must seat through (each +-; all zero: no press)."""

    translation: float
    rotation: float
    spring: float
    preload: float
    force_limit: float
    seat_gap: float
    tolerance: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def pressing(self) -> bool:
        return any(v > 0.0 for v in self.tolerance)

    @property
    def stiffness(self) -> np.ndarray:
        """(4,) [N/m, N/m, N*m/rad, N/m]: the arm's in y, z, theta and the head spring's in delta."""
        return np.array([self.translation, self.translation, self.rotation, self.spring])


@dataclass(frozen=True)
class Press:
    """A seating press: formation, the goal's label; contacts, its contacts' labels, and supports,
    the support each touches; offset (4,)
    [m, m, rad, 0], the commanded end's offset from the seated pose; forces (m,) [N], each
    contact's push at the seated pose on the holder as modelled; margin [N], the least margin
    over the tolerance (see the module)."""

    formation: str = ""
    contacts: tuple[str, ...] = ()
    supports: tuple[str, ...] = ()
    offset: np.ndarray = field(default_factory=lambda: np.zeros(4))
    forces: np.ndarray = field(default_factory=lambda: np.zeros(0))
    margin: float = 0.0

    @property
    def pressing(self) -> bool:
        """Whether the press moves the end at all (more than a nanometre in the task's units)."""
        return bool(np.linalg.norm(self.offset) > 1e-9)

    @property
    def support_forces(self) -> dict[str, float]:
        """Each support's force [N] at the press (the sum of its contacts': where two vertices
        touch one edge, how they share it is statically indeterminate, the sum is not)."""
        out: dict[str, float] = {}
        for support, f in zip(self.supports, self.forces):
            out[support] = out.get(support, 0.0) + float(f)
        return out


def pushes(forces: dict[str, float]) -> str:
    """Supports' forces [N] in words: 'bottom 5.00 N, top 1.08 N'."""
    return ", ".join(f"{name} {f:.2f} N" for name, f in sorted(forces.items()))


def placement_sensitivity(task: TaskGeometry, contacts: list[PrimitiveContact], q: np.ndarray,
                          pivot: np.ndarray) -> np.ndarray:
    """(m, 3) [m/m, m/m, m/rad]: how much each contact's signed distance at q (4,) opens per
    unit of the holder's placement (dy, dz, angle turned about pivot (2,) [m]), the supports
    moved rigidly and the spindle held. A part vertex x on a support edge of normal n opens by
    -n.dp + (R' n).(x - c) dangle; a support vertex s on a part edge of world normal n by
    n.dp + n.(R' (s - c)) dangle, with R' the quarter turn."""
    out = np.empty((len(contacts), 3))
    for i, c in enumerate(contacts):
        sup = task.support(c.support).polygon
        if c.type == "VE":
            x = task.part_vertices(q, c.part)[c.vertex]
            n = sup.normals[c.edge]
            out[i] = [-n[0], -n[1], float((_QUARTER @ n) @ (x - pivot))]
        else:
            n = rotation(q[2]) @ task.part_polygon(c.part).normals[c.edge]
            s = sup.vertices[c.vertex]
            out[i] = [n[0], n[1], float(n @ (_QUARTER @ (s - pivot)))]
    return out


class LinearSeat:
    """The contact model linearised at a seated configuration (see the module): gaps and forces
    of the goal's contacts for commanded offsets and holder placements.

    task, contacts (the goal's), q (4,) the seated configuration, seating: the arm and the head.
    The head's two stroke stops (delta >= 0, delta <= delta_max) are two more rows of the
    complementarity problem, after the goal's contacts; they belong to no support."""

    def __init__(self, task: TaskGeometry, contacts: list[PrimitiveContact], q: np.ndarray, seating: Seating):
        q = np.asarray(q, dtype=float)
        goal = np.array([c.gradient(task, q) for c in contacts])
        grad = np.vstack([goal, [[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, -1.0]]])
        phi = np.r_[[float(c.phi(task, q)) for c in contacts], q[3], task.head.delta_max - q[3]]
        compliance = 1.0 / seating.stiffness
        self.m = len(contacts)
        self.commanded = grad[:, :3]  # d e / d d [m/m, m/m, m/rad]
        self.placing = np.vstack([placement_sensitivity(task, contacts, q, seat_floor_centre(task)), np.zeros((2, 3))])
        # the gaps at q0 (a seat from the demonstrations is within micrometres of touching) and
        # the head spring's push on them (the head commanded to -preload) [m]
        self.rest = np.r_[np.zeros(3), -seating.preload - q[3]]
        self.pushed = phi + grad @ self.rest
        self.compliance = (grad * compliance) @ grad.T  # W [m/N]
        self.yielding = grad * compliance  # how far each row's unit force moves q [m/N, rad/N]
        names = sorted({c.support for c in contacts})
        self.supports = np.array([[c.support == n for c in contacts] + [False, False] for n in names], dtype=float)
        # directions along the seat: q moves without opening or closing a goal contact (task metric)
        weights = np.asarray(task.metric_weights, dtype=float)
        _, sv, vt = np.linalg.svd(goal / weights)
        rank = int(np.sum(sv > 1e-9 * max(sv.max(initial=0.0), 1.0)))
        self._along_w = vt[rank:]
        self._weights = weights
        sets = itertools.product((True, False), repeat=len(grad))
        self._sets = [(t, np.linalg.pinv(self.compliance[np.ix_(t, t)], rcond=1e-10)) for t in map(np.array, sets)]

    def solve(self, offsets: np.ndarray, placements: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gaps [m] and forces [N], each (n, k, m + 2) (the goal's contacts, then the head's
        stops), for offsets (n, 3) (dy, dz [m], dtheta [rad]) and placements (k, 3) (dy, dz [m],
        angle [rad]). Where no set of touching contacts solves the problem (the spindle wedged),
        the gaps and the forces are infinite."""
        e = (offsets @ self.commanded.T)[:, None, :] + (placements @ self.placing.T)[None, :, :] + self.pushed
        gaps = np.full(e.shape, np.inf)
        forces = np.full(e.shape, np.inf)
        found = np.zeros(e.shape[:2], dtype=bool)
        scale = 1e-9 + 1e-9 * np.abs(e).max(initial=0.0)
        for touching, inverse in self._sets:
            lam = np.zeros(e.shape)
            if touching.any():
                lam[..., touching] = -e[..., touching] @ inverse.T
            g = e + lam @ self.compliance.T
            ok = ~found & np.all(lam >= -1e-9, axis=-1) & np.all(g >= -scale, axis=-1) \
                & np.all(np.abs(g[..., touching]) <= scale, axis=-1)
            gaps[ok], forces[ok] = np.maximum(g[ok], 0.0), np.maximum(lam[ok], 0.0)
            found |= ok
        return gaps, forces

    def drift(self, offsets: np.ndarray) -> np.ndarray:
        """(n,) [m, task metric]: how far the spindle moves along its seat (not into or out of a
        goal contact) for each offset (n, 3) on the holder as modelled."""
        forces = self.solve(offsets, np.zeros((1, 3)))[1][:, 0, :]
        moved = np.c_[offsets, np.zeros(len(offsets))] + self.rest + forces @ self.yielding
        return np.linalg.norm((moved * self._weights) @ self._along_w.T, axis=1)

    def margin(self, offsets: np.ndarray, placements: np.ndarray, seating: Seating) -> np.ndarray:
        """(n,) [N] the least margin of each offset over the placements: of the jam limit over
        the largest support force, and of k_t times the seat rule's gap over the largest gap of a
        goal contact (at most k_t seat_gap: every contact touching everywhere)."""
        gaps, forces = self.solve(offsets, placements)
        jam = seating.force_limit - (forces @ self.supports.T).max(axis=-1)
        seat = seating.translation * (seating.seat_gap - gaps[..., :self.m].max(axis=-1))
        return np.minimum(jam, seat).min(axis=-1)


def _grid(axes: list[np.ndarray]) -> np.ndarray:
    """(n0 n1 n2, 3): every combination of the three axes' values, the last varying fastest."""
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _box(tolerance: np.ndarray, points: int) -> np.ndarray:
    """(points**3, 3): a grid over the box +-tolerance (3,)."""
    return _grid([np.linspace(-t, t, points) for t in tolerance])


def _best(seat: LinearSeat, candidates: np.ndarray, placements: np.ndarray, seating: Seating,
          weights: np.ndarray) -> tuple[np.ndarray, float]:
    """Of the candidates that leave the spindle on its seat (within SEAT_DRIFT in the task's
    metric, weights (3,)), the shortest within MARGIN_SLACK of the widest margin; and its margin [N]."""
    stays = seat.drift(candidates) <= SEAT_DRIFT
    if not stays.any():
        raise SeatingError(f"no offset of the {len(candidates)} searched keeps the spindle within "
                           f"{1e3 * SEAT_DRIFT:g} mm of its seat")
    candidates = candidates[stays]
    # rounded far below what matters and far above round-off, so that candidates equal but for
    # the last bits (mirror images) are ties, broken by their order, on every CPU
    margin = np.round(seat.margin(candidates, placements, seating), 9)
    near = np.flatnonzero(margin >= margin.max() - MARGIN_SLACK)
    k = near[np.argmin(np.round(np.linalg.norm(candidates[near] * weights, axis=1), 12))]
    return candidates[k], float(margin[k])


def search_offset(seat: LinearSeat, seating: Seating, weights: np.ndarray) -> tuple[np.ndarray, float]:
    """The press's offset (3,) [m, m, rad] and its margin [N]: a 13-point grid per coordinate
    within three times the tolerance (its largest side in the task's metric, weights (3,) [m/m,
    m/m, m/rad]), refined twice to a 9-point grid over the cells around the best."""
    tol = np.asarray(seating.tolerance, dtype=float)
    placements = _box(tol, SEAT_GRID)
    span = 3.0 * float(np.max(tol * weights))
    centre, half = np.zeros(3), span
    for points, cells in ((13, 2), (9, 1), (9, 0)):  # the next grid spans this many cells each side of the best
        axes = [np.linspace(c - half / w, c + half / w, points) for c, w in zip(centre, weights)]
        centre, margin = _best(seat, _grid(axes), placements, seating, weights)
        half = cells * 2.0 * half / (points - 1)
    return centre, margin


def seating_press(task: TaskGeometry, formation: str | None, q: np.ndarray, seating: Seating) -> Press:
    """The press at the seated configuration q (4,) into a formation (its label); no press for
    no formation, a formation without contacts (free space) or a seating without tolerance."""
    contacts = sorted(parse_formation(formation, task)) if formation else []
    if not contacts or not seating.pressing:
        return Press(formation or "")
    seat = LinearSeat(task, contacts, q, seating)
    offset, margin = search_offset(seat, seating, np.asarray(task.metric_weights[:3], dtype=float))
    forces = seat.solve(offset[None, :], np.zeros((1, 3)))[1][0, 0, :seat.m]
    press = Press(formation, tuple(c.label for c in contacts), tuple(c.support for c in contacts),
                  np.r_[offset, 0.0], forces, margin)
    if margin < 0.0:
        log.warning("the seating press into %s cannot seat every contact and keep every support under %g N over "
                    "the placement tolerance +-%.2f mm, +-%.2f mm, +-%.2f deg (least margin %.2f N)",
                    formation, seating.force_limit, 1e3 * seating.tolerance[0], 1e3 * seating.tolerance[1],
                    np.degrees(seating.tolerance[2]), margin)
    return press


def with_press(command: np.ndarray, task: TaskGeometry, formation: str | None, seating: Seating) -> tuple[np.ndarray, Press]:
    """A C-space command (n, 4) that ends pressed into its goal formation: the command and one
    more point, its end plus the press (:func:`seating_press`); and the press. The command
    unchanged where the press does not move the end (no formation, free space, no tolerance)."""
    command = np.asarray(command, dtype=float)
    press = seating_press(task, formation, command[-1], seating)
    if not press.pressing:
        return command, press
    return np.vstack([command, command[-1] + press.offset]), press
