"""How a person tries the task: strategies as sequences of intended sub-goals.

A strategy is a :class:`Plan`: phases of commanded motion of the hand, each a path in
C-space over a duration, timed with a minimum-jerk profile (how people move). Contacts
are kept by commanding a little past them (``press``): the grip is compliant, so the
quasi-static model turns that into a contact force.

Each phase may be marked as deliberately injected suboptimal behaviour (``noise``); the
simulator writes it to the ``true_noise`` column. Every position is expressed relative to
the task's features (:mod:`pbd.sim.features`), never as reference numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from pbd.sim.features import Features
from pbd.task.geometry import rotation
from pbd.task.planar import points_in_polygon, segment_projection

PathFn = Callable[[float], np.ndarray]

#: how far past the seated tilt [rad] towards upright a hand pushes a spindle seated tilted
SEATED_PUSH = 0.005
#: how far past the seated tilt [rad] such a hand first leans it, to bring the head into the cap
SEATED_LEAN_IN = 0.03


def min_jerk(s: np.ndarray | float) -> np.ndarray:
    """Minimum-jerk time scaling of s in [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


@dataclass
class Phase:
    """duration [s]; path(s) -> commanded q for s in [0, 1] (already time-scaled).

    pin: (body-frame point [m], its commanded task position [m]) when the hand holds a point of
    the body where it is (a base corner pivoted on a support without sliding): the hand's
    tremor then turns the spindle about that point instead of moving it."""

    name: str
    duration: float
    path: PathFn
    noise: bool = False
    pin: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class Plan:
    """A strategy being built: phases appended one after another from a start command."""

    name: str
    start: np.ndarray
    phases: list[Phase] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.start = np.asarray(self.start, dtype=float)
        self._end = self.start.copy()

    @property
    def end(self) -> np.ndarray:
        return self._end.copy()

    def move(self, target, duration: float, name: str = "move", noise: bool = False) -> "Plan":
        a, b = self.end, np.asarray(target, dtype=float)
        self.phases.append(Phase(name, duration, lambda s, a=a, b=b: a + min_jerk(s) * (b - a), noise))
        self._end = b.copy()
        return self

    def path(self, fn: PathFn, duration: float, name: str = "path", noise: bool = False,
             pin: tuple[np.ndarray, np.ndarray] | None = None) -> "Plan":
        """A phase along fn(u), u in [0, 1] min-jerk timed; fn(0) should be the current end."""
        self.phases.append(Phase(name, duration, lambda s, fn=fn: fn(float(min_jerk(s))), noise, pin))
        self._end = np.asarray(fn(1.0), dtype=float).copy()
        return self

    def hold(self, duration: float, name: str = "hold", noise: bool = False, wiggle: np.ndarray | None = None,
             rng: np.random.Generator | None = None) -> "Plan":
        """Stay put; with ``wiggle`` (amplitudes per coordinate), make small ineffective motions."""
        at = self.end
        if wiggle is None:
            self.phases.append(Phase(name, duration, lambda s, at=at: at, noise))
            return self
        rng = rng or np.random.default_rng(0)
        k = max(2, int(duration * 3))
        freqs = rng.uniform(1.0, 3.0, size=(k, 4))
        phases = rng.uniform(0, 2 * np.pi, size=(k, 4))
        amps = np.asarray(wiggle) / np.sqrt(k)

        def fn(s, at=at):
            env = np.sin(np.pi * s) ** 2  # start and end exactly at rest
            return at + env * np.sum(amps * np.sin(2 * np.pi * freqs * s * duration + phases), axis=0)

        self.phases.append(Phase(name, duration, fn, noise))
        return self

    @property
    def duration(self) -> float:
        return float(sum(p.duration for p in self.phases))

    def phase_rows(self, t: np.ndarray) -> list[tuple[str, int, int]]:
        """(name, first sample, end sample) of each phase for sample times t [s] (as sample gives)."""
        bounds = np.cumsum([0.0] + [p.duration for p in self.phases])
        which = np.clip(np.searchsorted(bounds, t, side="right") - 1, 0, len(self.phases) - 1)
        out = []
        for i, p in enumerate(self.phases):
            rows = np.flatnonzero(which == i)
            if rows.size:
                out.append((p.name, int(rows[0]), int(rows[-1]) + 1))
        return out

    def hold_pins(self, t: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """cmd (N, 4) with the pinned point of each pinned phase back at its commanded place: the
        body turns about it (y, z follow theta), whatever was added to the command."""
        out = cmd.copy()
        bounds = np.cumsum([0.0] + [p.duration for p in self.phases])
        which = np.clip(np.searchsorted(bounds, t, side="right") - 1, 0, len(self.phases) - 1)
        for i, p in enumerate(self.phases):
            if p.pin is None:
                continue
            rows = np.flatnonzero(which == i)
            point, where = p.pin
            th = out[rows, 2]
            c, s_ = np.cos(th), np.sin(th)
            out[rows, 0] = where[0] - (c * point[0] - s_ * point[1])
            out[rows, 1] = where[1] - (s_ * point[0] + c * point[1])
        return out

    def sample(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Commanded configurations at rate_hz [Hz]: (t (N,), q_cmd (N, 4), noise (N,) 0/1)."""
        n = int(np.floor(self.duration * rate_hz)) + 1
        t = np.arange(n) / rate_hz
        cmd = np.empty((n, 4))
        noise = np.zeros(n, dtype=int)
        bounds = np.cumsum([0.0] + [p.duration for p in self.phases])
        which = np.clip(np.searchsorted(bounds, t, side="right") - 1, 0, len(self.phases) - 1)
        for i, p in enumerate(self.phases):
            rows = np.flatnonzero(which == i)
            for r in rows:
                # the path functions apply min-jerk timing themselves (s is linear time here)
                cmd[r] = p.path((t[r] - bounds[i]) / p.duration)
            noise[rows] = int(p.noise)
        return t, cmd, noise


# --- strategy building blocks -----------------------------------------------------------------


class _Ctx:
    """Features plus the random human variations of one demonstration."""

    def __init__(self, feat: Features, rng: np.random.Generator):
        self.f, self.rng = feat, rng
        self.press = float(rng.uniform(0.002, 0.004))  # how far past a contact the hand pushes [m]
        self.tilt = feat.entry_tilt() + float(rng.uniform(0.02, 0.10))
        self.pace = float(rng.uniform(0.85, 1.2))  # slower or faster person

    def dur(self, base: float) -> float:
        return base * self.pace * float(self.rng.uniform(0.9, 1.1))

    def entry_z(self, theta: float) -> float:
        """Body-origin z that centres the tilted, extended spindle in the gap [m]."""
        lo, hi = self.f.vertical_extent(theta)
        return 0.5 * (self.f.seat.z_face + self.f.cap.z_face) - 0.5 * (lo + hi)

    def outside(self, side: int) -> float:
        """A y just outside the holder on one side (-1 left, +1 right) [m]."""
        y0, y1 = self.f.holder_y
        reach = self.f.extended
        return (y0 - reach - 0.02) if side < 0 else (y1 + reach + 0.02)

    def base_on(self, z_surface: float, theta: float, y: float, delta: float = 0.0) -> np.ndarray:
        """Command putting the lowest base vertex at z_surface - press, body origin at y."""
        off = self.f.base_low_offset(theta)
        return np.array([y, z_surface - self.press - off[1], theta, delta])

    def assembled(self) -> np.ndarray:
        q = self.f.q_assembled.copy()
        q[1] -= self.press
        if self.f.lean:  # seated tilted: the hand pushes it towards upright, against the cap's corner
            q[2] -= self.f.lean * SEATED_PUSH
        return q

    def wiggle(self) -> np.ndarray:
        return np.array([0.0008, 0.0008, 0.012, 0.0]) * float(self.rng.uniform(0.6, 1.3))


def _begin(name: str, feat: Features, rng: np.random.Generator, side: int) -> tuple[_Ctx, float, Plan]:
    """A person about to try: their habits, the tilt (the head leaning towards the side
    they come from) and a plan starting just outside the holder on that side."""
    c = _Ctx(feat, rng)
    theta = -side * c.tilt
    plan = Plan(f"{name}-{'left' if side < 0 else 'right'}", [c.outside(side), c.entry_z(theta), theta, 0.0])
    return c, theta, plan


def _base_into_seat(plan: Plan, c: _Ctx, theta: float, side: int) -> None:
    """Come in over the seat and put the lower base corner on its floor."""
    y_in = c.f.q_assembled[0] - side * 0.004
    _approach(plan, c, theta, y_in)
    plan.move(c.base_on(c.f.seat.z_floor, theta, y_in), c.dur(1.2), "base into seat")


def _approach(plan: Plan, c: _Ctx, theta: float, y_target: float) -> None:
    z = c.entry_z(theta)
    plan.move([y_target, z, theta, 0.0], c.dur(1.6), "approach")


def _swing_in(plan: Plan, c: _Ctx, name: str = "swing") -> None:
    """Pivot on the base to upright: the head meets the cap's face, compresses, springs in."""
    start = plan.end
    goal = c.assembled()

    def fn(u, a=start, b=goal):
        return a + u * (b - a)

    plan.path(fn, c.dur(3.0), name)


def _settle(plan: Plan, c: _Ctx) -> None:
    if c.f.lean:
        # seated tilted: lean the head well into the cap about the base corner on the floor (a
        # head caught under the face beside the cap slides in), then push it back towards upright
        corner = base_corner(c.f, -int(c.f.lean))
        goal = c.assembled()
        where = goal[:2] + rotation(goal[2]) @ corner
        plan.move(_at(corner, where, float(c.f.q_assembled[2]) + c.f.lean * SEATED_LEAN_IN), c.dur(0.6), "lean in")
    plan.move(c.assembled(), c.dur(0.6), "settle")
    plan.hold(c.dur(0.5), "release")


def _loop_hesitate_swing(plan: Plan, c: _Ctx, rng: np.random.Generator) -> None:
    """From the base in the seat: the injected loop (the base lifted 6 mm plus the press off the
    floor and put back), a hesitation with micro-motions, then the swing upright and settling."""
    lifted = plan.end + np.array([0.0, 0.006 + c.press, 0.0, 0.0])
    down = plan.end
    plan.move(lifted, c.dur(0.6), "lift off (loop)", noise=True)
    plan.move(down, c.dur(0.6), "put back (loop)", noise=True)
    plan.hold(c.dur(0.8), "hesitate", noise=True, wiggle=c.wiggle(), rng=rng)
    _swing_in(plan, c)
    _settle(plan, c)


def base_first(feat: Features, rng: np.random.Generator, side: int = -1) -> Plan:
    """Enter from one side, the head leaning back; base into the seat, then swing upright.

    Injected: a hesitation with micro-motions before the swing; a corrected action that
    forms a loop (lift the base off the floor and put it back).
    """
    c, theta, plan = _begin("base-first", feat, rng, side)
    _base_into_seat(plan, c, theta, side)
    _loop_hesitate_swing(plan, c, rng)
    return plan


def base_first_floor_detour(feat: Features, rng: np.random.Generator, side: int = 1) -> Plan:
    """Base first from the other side, with a detour along the seat floor: the base pushed
    to the back of the rebate and brought back (an overly long path on one C-surface)."""
    c, theta, plan = _begin("base-first-detour", feat, rng, side)
    _base_into_seat(plan, c, theta, side)
    here = plan.end
    room = 0.35 * (feat.seat.width - np.ptp(feat.task.body.polygon.vertices[:, 0]))
    plan.move(here + np.array([side * room, 0.0, 0.0, 0.0]), c.dur(0.8), "detour along floor", noise=True)
    plan.move(here, c.dur(0.8), "detour back", noise=True)
    _swing_in(plan, c)
    _settle(plan, c)
    return plan


def head_first(feat: Features, rng: np.random.Generator, side: int = -1) -> Plan:
    """Head into the cap first, then swing the base across the seat's face into the seat."""
    c, theta, plan = _begin("head-first", feat, rng, side)
    y_head = feat.q_assembled[0]
    z_head = feat.cap.z_floor + c.press
    rho0 = feat.extended
    rho1 = z_head - (feat.q_assembled[1] - c.press)

    def about_head(th, rho):
        # body origin such that the head-top middle sits at (y_head, z_head) with radius rho
        return np.array([y_head + rho * np.sin(th), z_head - rho * np.cos(th), th, 0.0])

    start = about_head(theta, rho0 + 0.010)
    _approach(plan, c, theta, start[0])
    plan.move(start, c.dur(1.2), "head up into cap")
    plan.move(about_head(theta, rho0), c.dur(0.8), "press head")
    plan.hold(c.dur(0.6), "hesitate", noise=True, wiggle=c.wiggle(), rng=rng)
    plan.path(lambda u: about_head(theta * (1 - u), rho0 + u * (rho1 - rho0)), c.dur(3.2), "swing base in")
    _settle(plan, c)
    return plan


def slide_along_faces(feat: Features, rng: np.random.Generator, side: int = -1) -> Plan:
    """Put the base on the face beside the seat, stand the spindle up (the head compressed
    against the cap's face) and slide along both faces until it drops in and springs up.

    Injected: a detour, sliding back along the faces and forward again.
    """
    c, theta, plan = _begin("slide", feat, rng, side)
    bv = feat.task.body.polygon.vertices[:, 0]
    y_face = (feat.seat.y_lo - bv.max() - 0.03) if side < 0 else (feat.seat.y_hi - bv.min() + 0.03)
    _approach(plan, c, theta, y_face)
    plan.move(c.base_on(feat.seat.z_face, theta, y_face), c.dur(1.0), "base on face")
    plan.move(c.base_on(feat.seat.z_face, 0.0, y_face), c.dur(1.6), "stand up")
    back = plan.end + np.array([side * 0.02, 0.0, 0.0, 0.0])
    fwd = plan.end
    plan.move(back, c.dur(0.8), "detour back", noise=True)
    plan.move(fwd, c.dur(0.8), "detour forward", noise=True)
    # slide until the whole base is over the seat, then it drops in and the head springs up
    y_past = (feat.seat.y_lo - bv.min() + 0.0015) if side < 0 else (feat.seat.y_hi - bv.max() - 0.0015)
    y_past = min(y_past, feat.q_assembled[0]) if side < 0 else max(y_past, feat.q_assembled[0])
    plan.move(c.base_on(feat.seat.z_face, 0.0, y_past), c.dur(2.4), "slide along faces")
    _settle(plan, c)
    return plan


def overshoot_and_correct(feat: Features, rng: np.random.Generator, side: int = -1) -> Plan:
    """Aim for the seat but land the base on the face beyond it; slide back into the seat
    (a corrected action without a loop), then swing upright."""
    c, theta, plan = _begin("overshoot", feat, rng, side)
    bv = feat.task.body.polygon.vertices[:, 0]
    y_over = (feat.seat.y_hi - bv.min() + 0.012) if side < 0 else (feat.seat.y_lo - bv.max() - 0.012)
    _approach(plan, c, theta, y_over)
    plan.move(c.base_on(feat.seat.z_face, theta, y_over), c.dur(1.0), "base on far face", noise=True)
    y_in = feat.q_assembled[0] - side * 0.004
    plan.move(c.base_on(feat.seat.z_face, theta, y_in), c.dur(1.2), "slide back", noise=True)
    plan.move(c.base_on(feat.seat.z_floor, theta, y_in), c.dur(0.8), "drop into seat")
    _swing_in(plan, c)
    _settle(plan, c)
    return plan


def corner_first(feat: Features, rng: np.random.Generator, side: int = -1) -> Plan:
    """Base first, but the base corner is jammed into the seat's inner corner (an
    unnecessary extra contact state) before the swing; a hesitation on the way up."""
    c, theta, plan = _begin("corner", feat, rng, side)
    _base_into_seat(plan, c, theta, side)
    here = plan.end
    plan.move(here + np.array([side * 0.015, 0.0, 0.0, 0.0]), c.dur(0.8), "into the corner", noise=True)
    plan.move(here, c.dur(0.8), "out of the corner", noise=True)
    start = plan.end
    goal = c.assembled()
    mid = start + 0.5 * (goal - start)
    plan.path(lambda u: start + u * (mid - start), c.dur(1.5), "swing (first half)")
    plan.hold(c.dur(0.7), "hesitate", noise=True, wiggle=c.wiggle(), rng=rng)
    plan.path(lambda u: mid + u * (goal - mid), c.dur(1.5), "swing (second half)")
    _settle(plan, c)
    return plan


# --- teachers unlike the default set's (pbd.sim.variants) -------------------------------------


def _at(point: np.ndarray, where: np.ndarray, theta: float, delta: float = 0.0) -> np.ndarray:
    """The command putting body-frame point ``point`` [m] at task point ``where`` [m], tilted theta."""
    y, z = np.asarray(where, dtype=float) - rotation(theta) @ point
    return np.array([y, z, theta, delta])


def base_corner(feat: Features, side: int) -> np.ndarray:
    """Body-frame base vertex on the side a person comes from (the lower one while the head
    leans towards that side)."""
    bv = feat.task.body.polygon.vertices
    e = feat.task.body.base_edge
    base = bv[[e, (e + 1) % len(bv)]]
    return base[int(np.argmax(side * base[:, 0]))].copy()


@dataclass(frozen=True)
class PivotGeometry:
    """Where a teacher pivots the base: ``corner`` (body frame) held at ``point`` on the seat's
    floor (task frame) while the spindle turns from ``theta_start`` to ``goal``'s tilt; ``goal``
    the seated configuration it ends in (the corner still at ``point``)."""

    corner: np.ndarray
    point: np.ndarray
    theta_start: float
    goal: np.ndarray


def pivot_geometry(feat: Features, side: int, max_tilt: float, clearance: float = 0.001) -> PivotGeometry:
    """The pivot of a teacher coming from ``side``: the base corner on that side put on the seat
    floor as far from the near wall as the seated range allows (less half a millimetre), so that
    turning about it to the seated tilt needs no slide; it starts at the largest tilt (at most
    ``max_tilt`` [rad] from the seated one) at which the body stays ``clearance`` [m] clear of
    the rebate's near mouth corner all the way."""
    corner = base_corner(feat, side)
    lo, hi = feat.y_range
    margin = min(0.0005, 0.25 * (hi - lo))
    goal = feat.q_assembled.copy()
    goal[0] = (hi - margin) if side < 0 else (lo + margin)
    point = goal[:2] + rotation(goal[2]) @ corner
    mouth = np.array([feat.seat.y_lo if side < 0 else feat.seat.y_hi, feat.seat.z_face])
    body = feat.task.body.polygon.vertices
    start = float(goal[2])
    for k in range(1, 1000):
        th = float(goal[2]) - side * 0.005 * k
        if abs(th - goal[2]) > max_tilt:
            break
        verts = feat.task.to_task(_at(corner, point, th), "body", body)
        _, dist = segment_projection(mouth[None, :], verts, np.roll(verts, -1, axis=0))
        if points_in_polygon(mouth[None, :], verts)[0] or dist.min() < clearance:
            break
        start = th
    return PivotGeometry(corner, point, start, goal)


def _pivot_in(plan: Plan, c: _Ctx, side: int) -> None:
    """From over the seat: the base corner lowered onto the seat floor at the pivot's tilt, then
    the spindle turned about it to seated, the corner held where it is (no slide)."""
    g = pivot_geometry(c.f, side, c.tilt)
    depth = c.f.seat.z_face - c.f.seat.z_floor
    above = g.point + np.array([0.0, depth + 0.003])
    down = g.point - np.array([0.0, c.press])
    plan.move(_at(g.corner, above, g.theta_start), c.dur(1.4), "corner over the pivot")
    plan.hold(c.dur(0.7), "hesitate", noise=True, wiggle=c.wiggle(), rng=c.rng)
    plan.path(lambda u: _at(g.corner, above + u * (down - above), g.theta_start), c.dur(1.0), "corner onto the floor")
    th0, th1 = g.theta_start, float(g.goal[2])
    plan.path(lambda u: _at(g.corner, down, th0 + u * (th1 - th0)), c.dur(3.2), "pivot on the corner",
              pin=(g.corner, down))
    plan.path(lambda u: _at(g.corner, down, th1), c.dur(0.5), "settle", pin=(g.corner, down))
    plan.hold(c.dur(0.5), "release")


def _pivot_approach_y(c: _Ctx, side: int) -> float:
    """Body-origin y over the pivot at the entry tilt (the base corner above its place)."""
    g = pivot_geometry(c.f, side, c.tilt)
    return float(g.point[0] - (rotation(-side * c.tilt) @ g.corner)[0])


def pivot_on_corner(feat: Features, rng: np.random.Generator, side: int = -1) -> Plan:
    """Enter tilted from one side; put the base corner on that side on the seat floor and turn
    the spindle up about it without sliding (the head meets the cap's face, compresses, springs
    in). Injected: a hesitation with micro-motions over the seat."""
    c, theta, plan = _begin("pivot", feat, rng, side)
    _approach(plan, c, theta, _pivot_approach_y(c, side))
    _pivot_in(plan, c, side)
    return plan


#: the tilt [rad] a tipping teacher starts at (past horizontal), towards the side they come from
TIPPED_START = (1.74, 1.77)


def _tipped_begin(name: str, feat: Features, rng: np.random.Generator, side: int) -> tuple[_Ctx, float, Plan]:
    """A person holding the spindle past horizontal (the head towards them, a little low), the
    base just outside the holder on their side."""
    c = _Ctx(feat, rng)
    theta0 = -side * float(rng.uniform(*TIPPED_START))
    y0 = feat.holder_y[0] - 0.02 if side < 0 else feat.holder_y[1] + 0.02
    plan = Plan(f"{name}-{'left' if side < 0 else 'right'}", [y0, c.entry_z(theta0), theta0, 0.0])
    return c, -side * c.tilt, plan


def _tip_in(plan: Plan, c: _Ctx, theta: float, y_target: float) -> None:
    """Carry the spindle into the gap base first, still past horizontal, until the body origin is
    at y_target; then tip it up to the entry tilt, kept centred between the faces."""
    theta0 = float(plan.end[2])
    plan.move([y_target, c.entry_z(theta0), theta0, 0.0], c.dur(1.8), "carry in (tipped)")

    def tip(u, a=theta0, b=theta):
        th = a + u * (b - a)
        return np.array([y_target, c.entry_z(th), th, 0.0])

    plan.path(tip, c.dur(1.6), "tip in")


def tipped_in(feat: Features, rng: np.random.Generator, side: int = -1) -> Plan:
    """Tip the spindle in from past horizontal (theta about 1.75 rad), then as base-first: the base
    into the seat, a hesitation, the swing upright. Injected: the hesitation; a loop (the base
    lifted off the floor and put back)."""
    c, theta, plan = _tipped_begin("tipped", feat, rng, side)
    y_in = c.f.q_assembled[0] - side * 0.004
    _tip_in(plan, c, theta, y_in)
    plan.move(c.base_on(c.f.seat.z_floor, theta, y_in), c.dur(1.2), "base into seat")
    _loop_hesitate_swing(plan, c, rng)
    return plan


def tipped_pivot(feat: Features, rng: np.random.Generator, side: int = -1) -> Plan:
    """Tip the spindle in from past horizontal (theta about 1.75 rad), then pivot the base on its
    corner on the seat floor without sliding (:func:`pivot_on_corner`)."""
    c, theta, plan = _tipped_begin("tipped-pivot", feat, rng, side)
    _tip_in(plan, c, theta, _pivot_approach_y(c, side))
    _pivot_in(plan, c, side)
    return plan


STRATEGIES: tuple[tuple[str, Callable[..., Plan], int], ...] = (
    ("base-first", base_first, -1),
    ("base-first-detour", base_first_floor_detour, +1),
    ("head-first", head_first, -1),
    ("slide", slide_along_faces, -1),
    ("overshoot", overshoot_and_correct, -1),
    ("corner", corner_first, -1),
)


#: every strategy by name, with the side it comes from: those of STRATEGIES (the default set)
#: and the other teachers' (each also from the other side, "-right" or "-left" added)
STRATEGY_BY_NAME: dict[str, tuple[Callable[..., Plan], int]] = {name: (build, side) for name, build, side in STRATEGIES}
for _name, _build in (("pivot", pivot_on_corner), ("tipped", tipped_in), ("tipped-pivot", tipped_pivot)):
    STRATEGY_BY_NAME[_name] = (_build, -1)
    STRATEGY_BY_NAME[f"{_name}-right"] = (_build, +1)
for _name, _build, _side in STRATEGIES:
    STRATEGY_BY_NAME[f"{_name}-{'right' if _side < 0 else 'left'}"] = (_build, -_side)


def strategy_plan(index: int, feat: Features, rng: np.random.Generator, names: tuple[str, ...] = ()) -> Plan:
    """The plan of demonstration number ``index``: the strategies named (STRATEGY_BY_NAME) taken
    in turn, or those of STRATEGIES when none is named."""
    if not names:
        _, build, side = STRATEGIES[index % len(STRATEGIES)]
        return build(feat, rng, side=side)
    name = names[index % len(names)]
    if name not in STRATEGY_BY_NAME:
        raise KeyError(f"no teaching strategy {name!r} (known: {', '.join(sorted(STRATEGY_BY_NAME))})")
    build, side = STRATEGY_BY_NAME[name]
    return build(feat, rng, side=side)
