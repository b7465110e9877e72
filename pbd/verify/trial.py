"""One trial: the arm runs a motion against a holder, and the spindle seats, jams or does not.

Method. The arm's TCP commands the spindle's pose (y, z, theta) in the task plane: a motion is
the commanded configurations over time (:mod:`pbd.verify.motions` makes them from a trajectory
by forward kinematics). The arm holds the spindle with its Cartesian compliance (the robot
config's ``[compliance]``, :class:`robot.config.ComplianceConfig`): a spring between the
commanded and the actual pose, translational [N/m] and rotational [N*m/rad]. The head's
compression is the spring-loaded head's, not the gripper's: the head spring pushes it out and
the supports push it in. The spindle's actual configuration and its contact forces are those of
the quasi-static contact model (:class:`pbd.sim.quasistatic.QuasiStaticContact`: least elastic
energy without penetration, each contact's force its multiplier [N]) on the holder as it really
is, sample after sample.

Outcome (:class:`Trial`):

- seated: every contact of a goal formation within ``seat_gap`` [m] of touching (the distance of
  the vertex to the edge *segment*) at the end of the motion and over its last ``hold`` [s]
  (default 0: at the end; the model is quasi-static, so the arm holding its last pose keeps the
  spindle where the motion left it);
- time to seat [s]: the start of that last seated stretch;
- jam: a support force beyond the robot's ``force_limit`` [N] (the sum of the normal forces of
  the support's touching contacts: what the arm's collision reflex feels pushing on that part;
  it stops the arm there, the trial ends, not seated), or a spindle wedged so that no
  configuration satisfies the contacts (:class:`pbd.errors.WedgedError`); a contact model that
  fails otherwise (no convergence) ends the trial not seated, not jammed, and says so;
- peak force per support [N]: the largest of that sum over the motion;
- final error [m]: the C-space distance (the task's metric) between the actual and the
  commanded configuration at the end.

Free space is not projected: where the commanded configuration (head extended) clears every
support by more than 1.5 times the model's activation distance plus the way from the last actual
configuration, no contact can enter the model's linearisation on the way, and the spindle is
where the arm puts it (the projection's answer there, without its iterations).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pbd.errors import SimulationError, WedgedError
from pbd.sim.quasistatic import GripModel, QuasiStaticContact
from pbd.task.clearance import clearance
from pbd.task.contacts import PrimitiveContact, parse_formation
from pbd.task.geometry import TaskGeometry
from pbd.task.planar import segment_projection


@dataclass(frozen=True)
class SeatRule:
    """When a trial counts as seated: seat_gap [m], the largest gap of a goal contact; hold [s],
    how long before the end the spindle must already be seated."""

    seat_gap: float = 2.5e-4
    hold: float = 0.0


@dataclass(frozen=True)
class Motion:
    """A commanded motion of the spindle: name; t (n,) [s] from 0; q (n, 4) commanded
    configurations (y [m], z [m], theta [rad], delta [m]; delta is not commanded, see the module)."""

    name: str
    t: np.ndarray
    q: np.ndarray

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0


@dataclass
class Trial:
    """What one trial gave (see the module): motion name, the holder's placement (dy [m], dz [m],
    angle [rad]) against the one verified, seated, time_to_seat [s] (None: not seated), jammed, and
    why it jammed or the model failed (else ""), peak force [N] per support, final_error [m], and the trace: t [s], per-support force [N]
    (n, supports), actual q (n, 4)."""

    motion: str
    placement: tuple[float, float, float]
    seated: bool
    time_to_seat: float | None
    jammed: bool
    jam: str
    peak_force: dict[str, float]
    final_error: float
    t: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    force: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    q: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 4)))

    @property
    def max_force(self) -> float:
        """The largest support force of the trial [N]."""
        return max(self.peak_force.values(), default=0.0)


def contact_gaps(task: TaskGeometry, contacts: list[PrimitiveContact], q: np.ndarray) -> np.ndarray:
    """Distance [m] of each contact's vertex from its edge segment at configuration q, (m,)."""
    out = np.empty(len(contacts))
    for i, c in enumerate(contacts):
        sup = task.support(c.support).polygon
        if c.type == "VE":
            p = task.part_vertices(q, c.part)[c.vertex]
            a, b = sup.vertices[c.edge], sup.vertices[(c.edge + 1) % sup.n]
        else:
            p = task.to_part(q, c.part, sup.vertices[c.vertex][None, :])[0]
            poly = task.part_polygon(c.part)
            a, b = poly.vertices[c.edge], poly.vertices[(c.edge + 1) % poly.n]
        out[i] = segment_projection(p[None, :], a[None, :], b[None, :])[1][0, 0]
    return out


class TrialRunner:
    """Runs motions against one holder: the quasi-static model built once.

    task: the holder as it is for these trials; goals: the goal formations' labels;
    grip: the arm's compliance as the model's stiffnesses; force_limit [N]; rule: SeatRule.
    """

    def __init__(self, task: TaskGeometry, goals: list[str], grip: GripModel, force_limit: float,
                 rule: SeatRule = SeatRule()):
        self.task, self.force_limit, self.rule = task, force_limit, rule
        self.model = QuasiStaticContact(task, grip)
        self.goals = [sorted(parse_formation(g, task)) for g in goals]
        self.supports = list(task.support_names)

    def _room(self, motion: Motion) -> np.ndarray:
        """(n,) clearance [m] of each commanded configuration, head extended, from the supports."""
        q = motion.q.copy()
        q[:, 3] = 0.0
        return clearance(self.task, q).min_signed

    def _support_forces(self, contacts, forces) -> np.ndarray:
        out = np.zeros(len(self.supports))
        for c, f in zip(contacts, forces):
            out[self.supports.index(c.support)] += f
        return out

    def _seated(self, q: np.ndarray) -> bool:
        return any(float(contact_gaps(self.task, g, q).max()) <= self.rule.seat_gap for g in self.goals)

    def _step(self, current: np.ndarray, command: np.ndarray, room: float):
        """The actual configuration for one command and its support forces [N]."""
        target = command.copy()
        target[3] = 0.0  # in free space the head spring holds the head extended
        if room > 1.5 * self.model.activation + self.model.travel(target - current):
            return target, np.zeros(len(self.supports))
        st = self.model.project(current, command)
        return st.q, self._support_forces(st.contacts, st.forces)

    def run(self, motion: Motion, placement=(0.0, 0.0, 0.0)) -> Trial:
        """The trial of one motion (its first configuration taken as free, the head extended)."""
        room = self._room(motion)
        n = len(motion.t)
        q = np.zeros((n, 4))
        force = np.zeros((n, len(self.supports)))
        current = motion.q[0].copy()
        current[3] = 0.0
        jam, done = "", n
        for k in range(n):
            try:
                current, force[k] = self._step(current, motion.q[k], room[k])
            except WedgedError as exc:
                q[k] = current  # where it stuck
                jam, done = f"wedged at t = {motion.t[k]:.3f} s ({exc})", k + 1
                break
            except SimulationError as exc:
                q[k] = current
                return self._outcome(motion, placement, q[:k + 1], force[:k + 1], "",
                                     f"the contact model failed at t = {motion.t[k]:.3f} s ({exc})")
            q[k] = current
            if force[k].max() > self.force_limit:
                s = int(np.argmax(force[k]))
                jam, done = (f"{force[k, s]:.1f} N on {self.supports[s]} at t = {motion.t[k]:.3f} s, beyond the "
                             f"limit {self.force_limit:g} N"), k + 1
                break
        return self._outcome(motion, placement, q[:done], force[:done], jam)

    def _seated_since(self, q: np.ndarray) -> int | None:
        """The first sample of the seated stretch that ends the motion (None: not seated at the end)."""
        k = len(q)
        while k > 0 and self._seated(q[k - 1]):
            k -= 1
        return k if k < len(q) else None

    def _outcome(self, motion: Motion, placement, q, force, jam: str, failed: str = "") -> Trial:
        t = motion.t[: len(q)]
        time_to_seat = None
        start = None if jam or failed else self._seated_since(q)
        if start is not None and t[-1] - t[start] >= self.rule.hold:
            time_to_seat = float(t[start])
        peak = {s: float(force[:, i].max(initial=0.0)) for i, s in enumerate(self.supports)}
        k = len(q) - 1
        error = float(np.linalg.norm((q[k] - motion.q[k])[:3] * self.task.metric_weights[:3]))
        return Trial(motion.name, tuple(float(v) for v in placement), time_to_seat is not None, time_to_seat,
                     bool(jam), jam or failed, peak, error, t, force, q)
