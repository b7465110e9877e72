"""The seating press: how far past the seated pose the arm commands the spindle at the end of
the assembly, so that its compliance presses the spindle home.

Method. A commanded pose exactly on the seated configuration seats the spindle only on a holder
that is exactly where it was modelled. On one mounted a little off, the arm's spring pushes only
where a support is in the way: a contact on the other side stays open by the misplacement. An
impedance-controlled arm seats a part by commanding it past the seat, by more than the placement
tolerance, and letting the supports stop it; the contact forces are then the spring's (about the
translational stiffness [N/m] times the press depth [m]).

The press is the C-space offset (dy, dz [m], dtheta [rad], 0) of least norm in the task's metric
that closes every contact of the goal formation by ``depth`` [m] to first order: at the end
configuration q, with G the contacts' closed-form gradients d phi / d q
(:meth:`pbd.task.contacts.PrimitiveContact.gradient`), G[:, :3] d + G[:, 3] d_delta = -depth for
every contact, the spring-loaded head free to take up what it can along its axis (d_delta is not
commanded: the press leaves delta as it is). The equations along the head's column are taken out
(its projector), and the rest solved by least squares (numpy's lstsq, minimum norm). Computed on the
task's geometry as given; the direction does not hinge on millimetres of misplacement.

Sources: impedance-controlled insertion as in N. Hogan, "Impedance control: an approach to
manipulation", ASME J. Dyn. Syst. Meas. Control 107 (1985); the contacts' C-surfaces as in
Chen & Zelinsky, "Programing by Demonstration: Coping with Suboptimal Teaching Actions".
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from pbd.task.contacts import parse_formation
from pbd.task.geometry import TaskGeometry

log = logging.getLogger(__name__)

#: a press that closes a contact by less than half or more than one and a half times its depth
#: is not the press asked for: the formation's contacts oppose one another
CLOSURE_SPREAD = 0.5


@dataclass(frozen=True)
class Press:
    """A seating press: formation, the goal's label; depth [m], the closure aimed at; offset (4,)
    [m, m, rad, 0], the C-space offset of the commanded end; closed (one per contact) [m], how
    far it closes each of the formation's contacts to first order (the head free)."""

    formation: str = ""
    depth: float = 0.0
    offset: np.ndarray = field(default_factory=lambda: np.zeros(4))
    closed: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def pressing(self) -> bool:
        """Whether the press moves the end at all (more than a nanometre in the task's units)."""
        return bool(np.linalg.norm(self.offset) > 1e-9)

    @property
    def achieved(self) -> float:
        """The least closure of a contact [m] (0 with no press)."""
        return float(self.closed.min()) if self.pressing and len(self.closed) else 0.0


def seating_press(task: TaskGeometry, formation: str | None, q: np.ndarray, depth: float) -> Press:
    """The press at configuration q (4,) into a formation (its label) by depth [m]; no press for
    no formation, a formation without contacts (free space) or no depth. Warns when the
    formation's contacts oppose (some closed by less than half the depth or more than one and a
    half times it)."""
    contacts = sorted(parse_formation(formation, task)) if formation else []
    q = np.asarray(q, dtype=float)
    if not contacts or depth <= 0.0:
        return Press(formation or "", 0.0)
    grad = np.array([c.gradient(task, q) for c in contacts])
    w = np.asarray(task.metric_weights[:3], dtype=float)
    head = grad[:, 3]
    keep = np.eye(len(contacts))
    if np.linalg.norm(head) > 0.0:
        keep -= np.outer(head, head) / float(head @ head)
    scaled = np.linalg.lstsq(keep @ (grad[:, :3] / w), keep @ np.full(len(contacts), -depth), rcond=1e-9)[0]
    offset = np.r_[scaled / w, 0.0]
    closed = closing(grad, offset, depth)
    worst = int(np.argmax(np.abs(closed - depth)))
    if abs(closed[worst] - depth) > CLOSURE_SPREAD * depth:
        log.warning("the seating press into %s closes %s by %.2f mm (aimed at %.2f mm): its contacts oppose",
                    formation, contacts[worst].label, 1e3 * closed[worst], 1e3 * depth)
    return Press(formation, depth, offset, closed)


def closing(grad: np.ndarray, offset: np.ndarray, depth: float) -> np.ndarray:
    """How far [m] a press offset (4,) closes each contact to first order (one value per
    contact), gradients grad (one row d phi / d q per contact), the head taking up along its axis
    the least-squares share of the aim ``depth`` [m]."""
    move = grad[:, :3] @ offset[:3]
    head = grad[:, 3]
    d_delta = float(head @ (-depth - move)) / float(head @ head) if np.linalg.norm(head) > 0.0 else 0.0
    return -(move + head * d_delta)


def with_press(command: np.ndarray, task: TaskGeometry, formation: str | None, depth: float) -> tuple[np.ndarray, Press]:
    """A C-space command (n, 4) that ends pressed into its goal formation: the command and one
    more point, its end plus the press (:func:`seating_press`); and the press. The command
    unchanged where the press does not move the end (no formation, free space, no depth)."""
    command = np.asarray(command, dtype=float)
    press = seating_press(task, formation, command[-1], depth)
    if not press.pressing:
        return command, press
    return np.vstack([command, command[-1] + press.offset]), press
