"""Time-parameterisation of a joint path: phase-plane TOPP, then Ruckig between knots on s.

The community Ruckig computes state-to-state motions only, so path following is built here:

1. The joint path ``q(s)`` is a cubic spline through the IK waypoints, ``s`` the C-space arc
   length [m]. Every joint follows it exactly whatever the time law ``s(t)`` is, so the
   executed tool path deviates from the plan only by the spline between waypoints.
2. A time-optimal velocity profile ``x(s) = sdot^2`` under joint velocity and acceleration
   limits (the acceleration limits scaled by ``acceleration_margin``), the TCP and rotation
   speed caps while in contact (or everywhere in reduced-speed mode) and a cap keeping the
   path-curvature part of the jerk ``q''' sdot^3`` within a share of the jerk limit: the
   classic backward / forward passes on a grid (Bobrow; Pham's TOPP-RA in its simplest form),
   each step a closed-form bound vectorised over joints.
3. The time law ``s(t)`` is a chain of 1-DoF Ruckig state-to-state motions on ``s`` between
   knots at the profile's speed extrema (and where it rides its limit curve, and at most
   ``knot_interval`` apart), each knot at zero path acceleration: per piece a path-acceleration
   bound (what the joints' acceleration limits leave at the profile's speeds) and a jerk bound
   (what the joints' jerk limits leave after the curvature terms); knot speeds lowered by a
   backward and a forward pass with S-curves so every piece is feasible; ``sdot >= 0`` (no
   backing up along the path). Position, velocity and acceleration are continuous and the
   jerk bounded everywhere.
4. Every sample is checked by finite differences at the control rate (and by an optional
   caller's check, e.g. the TCP speed by forward kinematics); where a limit is exceeded the
   profile is lowered over that Ruckig piece and steps 2-3 repeat.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory
from scipy.interpolate import CubicSpline

from pbd.errors import PbdError

log = logging.getLogger(__name__)


class TimingError(PbdError):
    """The path could not be time-parameterised within the limits."""


@dataclass(frozen=True)
class JointLimits:
    """Per trajectory joint: velocity [unit/s], acceleration [unit/s^2], jerk [unit/s^3]."""

    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray


class JointPath:
    """q(s): a cubic spline (natural ends) through waypoints Q (n, dof) at path parameters s (n,) [m]."""

    def __init__(self, s: np.ndarray, Q: np.ndarray):
        self.s = np.asarray(s, dtype=float)
        self.Q = np.asarray(Q, dtype=float)
        if len(self.s) < 2:
            raise TimingError("a path needs at least two distinct waypoints")
        if np.any(np.diff(self.s) <= 0):
            raise TimingError("path parameters must increase strictly")
        self.spline = CubicSpline(self.s, self.Q, axis=0, bc_type="natural")
        self.d1, self.d2, self.d3 = (self.spline.derivative(k) for k in (1, 2, 3))

    @property
    def length(self) -> float:
        return float(self.s[-1] - self.s[0])

    def __call__(self, s: np.ndarray) -> np.ndarray:
        return self.spline(np.clip(s, self.s[0], self.s[-1]))


def _accel_bounds(qs: np.ndarray, qss: np.ndarray, amax: np.ndarray):
    """Per grid point and joint, the acceleration constraint  -a <= qs u + qss x <= a  written as
    u in [alpha + beta x, gamma + delta x]  (only joints with qs != 0; the others give x bounds)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        moving = np.abs(qs) > 1e-12
        inv = np.where(moving, 1.0 / np.where(moving, qs, 1.0), 0.0)
        lo_c = np.where(qs > 0, -amax, amax) * inv
        hi_c = np.where(qs > 0, amax, -amax) * inv
        slope = -qss * inv
    return moving, lo_c, slope, hi_c, slope


def max_velocity_curve(qs, qss, qsss, limits: JointLimits, accel_margin: float, sdot_cap: np.ndarray,
                       jerk_share: float = 0.3) -> np.ndarray:
    """The largest x = sdot^2 at each grid point that any feasible motion may have (N,), with
    the acceleration limits scaled by accel_margin."""
    v, a, j = limits.velocity, limits.acceleration * accel_margin, limits.jerk
    with np.errstate(divide="ignore"):
        x_vel = np.min((v / np.abs(qs)) ** 2, axis=1)
        x_jerk = np.min((jerk_share * j / np.abs(qsss)) ** (2.0 / 3.0), axis=1)
        # Joints standing still along the path still feel the curvature: |qss| x <= a.
        x_still = np.min(np.where(np.abs(qs) <= 1e-12, a / np.abs(qss), np.inf), axis=1)
    moving, alpha, beta, gamma, delta = _accel_bounds(qs, qss, a)
    # u_lo(x) <= u_hi(x): for every pair (i, k) of moving joints, alpha_i + beta_i x <= gamma_k + delta_k x.
    coef = beta[:, :, None] - delta[:, None, :]
    rhs = gamma[:, None, :] - alpha[:, :, None]
    both = moving[:, :, None] & moving[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(both & (coef > 1e-15), rhs / coef, np.inf)
    x_acc = bound.reshape(len(qs), -1).min(axis=1)
    return np.minimum.reduce([x_vel, x_jerk, x_still, np.maximum(x_acc, 0.0), sdot_cap ** 2])


def topp(s: np.ndarray, qs: np.ndarray, qss: np.ndarray, mvc: np.ndarray, amax: np.ndarray) -> np.ndarray:
    """Time-optimal x = sdot^2 on grid s under x <= mvc and |qs u + qss x| <= amax, at rest at both ends."""
    n = len(s)
    ds = np.diff(s)
    moving, alpha, beta, gamma, delta = _accel_bounds(qs, qss, amax)
    back = np.empty(n)
    back[-1] = 0.0
    for k in range(n - 2, -1, -1):
        # Largest x with x + 2 ds u_lo(x) <= back[k+1], u_lo(x) = max_i alpha_i + beta_i x.
        m = moving[k]
        c = 1.0 + 2.0 * ds[k] * beta[k, m]
        r = back[k + 1] - 2.0 * ds[k] * alpha[k, m]
        with np.errstate(divide="ignore", invalid="ignore"):
            lim = np.where(c > 1e-15, r / c, np.inf)
        back[k] = max(0.0, min(mvc[k], lim.min(initial=np.inf)))
    x = np.empty(n)
    x[0] = 0.0
    for k in range(n - 1):
        m = moving[k]
        u_hi = np.min(gamma[k, m] + delta[k, m] * x[k], initial=np.inf)
        x[k + 1] = max(0.0, min(back[k + 1], x[k] + 2.0 * ds[k] * u_hi))
    x[-1] = 0.0
    return x


def profile_times(s: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Times at the grid points for a profile x = sdot^2 (trapezoidal in sdot) [s]."""
    v = np.sqrt(np.maximum(x, 0.0))
    ds = np.diff(s)
    vm = v[:-1] + v[1:]
    with np.errstate(divide="ignore"):
        dt = np.where(vm > 0, 2.0 * ds / vm, np.inf)
    if not np.all(np.isfinite(dt)):
        raise TimingError("the velocity profile stops inside the path (a limit leaves no feasible speed)")
    return np.concatenate([[0.0], np.cumsum(dt)])


@dataclass
class TimeLaw:
    """s(t) as a chain of 1-DoF Ruckig trajectories; starts [s] holds each piece's start time."""

    pieces: list
    starts: np.ndarray
    duration: float
    s_end: float
    knot_s: np.ndarray  # path position of every knot [m] (pieces run between consecutive ones)

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, sdot, sddot) at times t (m,) [s]; after the end the path stays at rest at its end."""
        t = np.asarray(t, dtype=float)
        s, v, a = np.empty(len(t)), np.zeros(len(t)), np.zeros(len(t))
        k = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.pieces) - 1)
        for i, (ti, ki) in enumerate(zip(t, k)):
            if ti >= self.duration:
                s[i] = self.s_end
                continue
            p, vv, aa = self.pieces[ki].at_time(ti - self.starts[ki])
            s[i], v[i], a[i] = p[0], vv[0], aa[0]
        return s, v, a


def scurve_distance(v1: float, v2: float, amax: float, jmax: float) -> float:
    """Least distance [m] to change speed from v1 to v2 [m/s] starting and ending at zero
    acceleration, with |acceleration| <= amax and |jerk| <= jmax (an S-curve)."""
    dv = abs(v2 - v1)
    T = dv / amax + amax / jmax if dv >= amax * amax / jmax else 2.0 * np.sqrt(dv / jmax)
    return 0.5 * (v1 + v2) * T


def _reachable(v_other: float, ds: float, amax: float, jmax: float, cap: float) -> float:
    """The largest speed <= cap [m/s] from which (or to which) speed v_other is reached within ds [m]."""
    if cap <= v_other or scurve_distance(cap, v_other, amax, jmax) <= ds:
        return cap
    lo, hi = v_other, cap
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if scurve_distance(mid, v_other, amax, jmax) <= ds:
            lo = mid
        else:
            hi = mid
    return lo


def _extremum_knots(t: np.ndarray, sdot: np.ndarray, max_piece: float, riding: np.ndarray | None = None) -> np.ndarray:
    """Knot indices: both ends, every local extremum of the speed profile (so each piece only
    speeds up or only slows down), every grid point where the profile rides its limit curve
    (riding (N,) bool: a time-optimal piece there would hold speed above the profile and then
    brake), and more so that no piece lasts longer than max_piece [s]."""
    d = np.sign(np.diff(sdot))
    for k in range(1, len(d)):  # a plateau keeps the previous trend
        if d[k] == 0:
            d[k] = d[k - 1]
    turns = np.flatnonzero(d[1:] * d[:-1] < 0) + 1
    extra = np.flatnonzero(riding) if riding is not None else []
    base = np.unique(np.concatenate([[0], turns, extra, [len(t) - 1]]).astype(int))
    out = [base[:1]]
    for a, b in zip(base[:-1], base[1:]):
        n = int(np.ceil((t[b] - t[a]) / max_piece))
        if n > 1:
            out.append(np.unique(np.searchsorted(t, t[a] + (t[b] - t[a]) * np.arange(1, n) / n)))
        out.append([b])
    idx = np.unique(np.concatenate(out))
    return idx


def ruckig_time_law(s: np.ndarray, x: np.ndarray, t: np.ndarray, limits: JointLimits, qs: np.ndarray,
                    qss: np.ndarray, qsss: np.ndarray, max_piece: float, cap: np.ndarray | None = None,
                    room_scale: np.ndarray | None = None, mvc: np.ndarray | None = None) -> TimeLaw:
    """The time law s(t): 1-DoF Ruckig state-to-state motions on s between knots of the
    time-optimal profile x = sdot^2 (N,) on grid s with times t.

    Knots sit at the profile's speed extrema (and at most max_piece [s] apart), each at zero
    path acceleration. Each piece gets the path-acceleration bound the joints' acceleration
    limits allow at the piece's top speed and a jerk bound (what the joints' jerk limits leave
    after the curvature terms). Knot speeds are then lowered where needed by a backward and a
    forward pass with S-curves, so that every piece is feasible; Ruckig computes each piece
    time-optimally without exceeding its end speeds, nor the lowest path-speed cap (N,) [m/s]
    over the piece; room_scale (N,) scales the acceleration bounds (lowered where a sample overshot)."""
    sd = np.sqrt(np.maximum(x, 0.0))
    riding = (x >= 0.97 * mvc) & (x > 0) if mvc is not None else None
    knots = _extremum_knots(t, sd, max_piece, riding)
    moving, alpha, beta, gamma, delta = _accel_bounds(qs, qss, limits.acceleration)
    j = limits.jerk
    m = len(knots) - 1
    amax, jmax = np.empty(m), np.empty(m)
    v = sd[knots].copy()
    with np.errstate(invalid="ignore"):
        u_lo = np.where(moving, alpha + beta * x[:, None], -np.inf).max(axis=1)
        u_hi = np.where(moving, gamma + delta * x[:, None], np.inf).min(axis=1)
    if room_scale is not None:
        u_lo, u_hi = u_lo * room_scale, u_hi * room_scale
    for p in range(m):
        seg = slice(knots[p], knots[p + 1] + 1)
        if cap is not None:
            c = float(cap[seg].min())
            v[p], v[p + 1] = min(v[p], c), min(v[p + 1], c)
        # A piece only speeds up or only slows down: its bound is the room the joints'
        # acceleration limits leave in that direction at the profile's own speeds.
        room = float((u_hi[seg] if v[p + 1] >= v[p] else -u_lo[seg]).min())
        # Where the profile rides the curvature limit that room can vanish; then take the room
        # both directions share at a lowered top speed (the knot speeds get lowered to match).
        xs, mv = float(x[seg].max()), moving[seg]
        for _ in range(40):
            lo = np.where(mv, alpha[seg] + beta[seg] * xs, -np.inf).max()
            hi = np.where(mv, gamma[seg] + delta[seg] * xs, np.inf).min()
            if lo < -0.05 * hi and hi > 0:
                break
            xs *= 0.8
        shared = float(min(hi, -lo)) * (float(room_scale[seg].min()) if room_scale is not None else 1.0)
        if shared >= room:
            v[p], v[p + 1] = min(v[p], np.sqrt(xs)), min(v[p + 1], np.sqrt(xs))
        amax[p] = float(np.clip(max(room, shared), 1e-6, 1e6))
        rest = j - 3.0 * np.abs(qss[seg]) * (sd[seg] * amax[p])[:, None] - np.abs(qsss[seg]) * (sd[seg] ** 3)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            js = np.where(np.abs(qs[seg]) > 1e-12, np.maximum(rest, 0.1 * j) / np.abs(qs[seg]), np.inf)
        jmax[p] = float(np.clip(0.9 * js.min(), 1e-6, 1e9))
    ds = np.diff(s[knots])
    v[0] = v[-1] = 0.0
    for k in range(m - 1, -1, -1):
        v[k] = _reachable(v[k + 1], ds[k], amax[k], jmax[k], v[k])
    for k in range(m):
        v[k + 1] = _reachable(v[k], ds[k], amax[k], jmax[k], v[k + 1])
    otg = Ruckig(1)
    pieces, starts, t0 = [], [], 0.0
    for k in range(m):
        traj = None
        for shrink in (1.0, 0.99, 0.95, 0.8, 0.5, 0.0):
            inp = InputParameter(1)
            inp.current_position, inp.current_velocity, inp.current_acceleration = [s[knots[k]]], [v[k]], [0.0]
            inp.target_position, inp.target_velocity, inp.target_acceleration = [s[knots[k + 1]]], [v[k + 1] * shrink], [0.0]
            inp.max_velocity, inp.min_velocity = [max(v[k], v[k + 1]) + 1e-12], [0.0]
            inp.max_acceleration, inp.max_jerk = [amax[k]], [jmax[k]]
            cand = Trajectory(1)
            try:
                ok = otg.calculate(inp, cand) in (Result.Working, Result.Finished)
            except RuckigError:
                ok = False
            if ok:
                traj = cand
                v[k + 1] *= shrink
                break
        if traj is None:
            raise TimingError(f"Ruckig found no motion from path position {s[knots[k]]:.4f} m to {s[knots[k + 1]]:.4f} m")
        pieces.append(traj)
        starts.append(t0)
        t0 += traj.duration
    return TimeLaw(pieces, np.array(starts), t0, float(s[-1]), s[knots])


@dataclass
class TimedPath:
    """The result: sampled times t (m,) [s], positions (m, dof), velocities (m, dof), and the
    path parameter s (m,) [m] of every sample; rounds: profile-lowering rounds that were needed."""

    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    s: np.ndarray
    duration: float
    rounds: int


def finite_difference_peaks(positions: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|velocity|, |acceleration|, |jerk| per sample and joint by finite differences at the rate."""
    dt = 1.0 / rate_hz
    v = np.abs(np.diff(positions, 1, axis=0)) / dt
    a = np.abs(np.diff(positions, 2, axis=0)) / dt ** 2
    j = np.abs(np.diff(positions, 3, axis=0)) / dt ** 3
    return v, a, j


def time_parameterise(path: JointPath, limits: JointLimits, sdot_cap: np.ndarray, rate_hz: float,
                      accel_margin: float = 0.95, knot_interval: float = 0.01, max_rounds: int = 20,
                      check=None) -> TimedPath:
    """Time-parameterise path under limits; sdot_cap (n,) [m/s] caps the path speed at each
    waypoint of the path (e.g. TCP speed while in contact). accel_margin: the fraction of the
    acceleration limits planned with; knot_interval: the longest Ruckig piece [s]. Samples at
    rate_hz [Hz], at rest at both ends; checks every sample and lowers the profile where needed.
    check(positions (m, dof), s (m,)) -> (m,) optional extra test: per sample the factor (<= 1)
    its speed must shrink by (e.g. the TCP speed measured by forward kinematics)."""
    s = path.s
    qs, qss, qsss = path.d1(s), path.d2(s), path.d3(s)
    cap = np.asarray(sdot_cap, dtype=float).copy()
    scale = np.ones(len(s))
    room_scale = np.ones(len(s))
    dt = 1.0 / rate_hz
    plan = JointLimits(limits.velocity, limits.acceleration * accel_margin, limits.jerk)
    for rounds in range(max_rounds):
        mvc = max_velocity_curve(qs, qss, qsss, plan, 1.0, cap, jerk_share=0.8) * scale ** 2
        # Between grid points the speed and the curvature both change: bound each grid point by
        # its neighbours too, so that no interval carries a speed its ends could not.
        mvc = np.minimum(mvc, np.minimum(np.r_[mvc[1:], mvc[-1]], np.r_[mvc[0], mvc[:-1]]))
        x = topp(s, qs, qss, mvc, plan.acceleration)
        law = ruckig_time_law(s, x, profile_times(s, x), plan, qs, qss, qsss, knot_interval, cap * scale, room_scale, mvc)
        n = int(np.ceil(law.duration / dt)) + 1
        t = np.arange(n) * dt
        ss, sd, _ = law.sample(t)
        ss = np.clip(ss, s[0], s[-1])
        if np.any(np.diff(ss) < -1e-12):
            raise TimingError("the time law moved backwards along the path")
        P = path(ss)
        V = path.d1(ss) * sd[:, None]
        V[-1] = 0.0
        fv, fa, fj = finite_difference_peaks(P, rate_hz)
        # Per sample, the factor its path speed would have to shrink by to meet every limit:
        # speed caps and velocities scale with sdot, accelerations with sdot^2, jerks with sdot^3.
        with np.errstate(divide="ignore", invalid="ignore"):
            factor = np.where(sd > 0, np.minimum(1.0, np.interp(ss, s, cap) / sd), 1.0)
        if check is not None:
            factor = np.minimum(factor, check(P, ss))
        counts = [int((factor < 1 - 1e-6).sum())]
        for arr, lim, width, power in ((fv, limits.velocity, 1, 1.0), (fa, limits.acceleration, 2, 0.5),
                                       (fj, limits.jerk, 3, 1.0 / 3.0)):
            ratio = np.minimum(1.0, (lim / np.maximum(arr, 1e-300)).min(axis=1) * (1 - 1e-9)) ** power
            counts.append(int((ratio < 1).sum()))
            for w in range(width + 1):
                factor[w:w + len(ratio)] = np.minimum(factor[w:w + len(ratio)], ratio)
        bad = factor < 1 - 1e-6
        if not bad.any():
            return TimedPath(t, P, V, ss, float(t[-1]), rounds)
        # Lower the profile over the whole Ruckig piece of each offending sample (and a few grid
        # steps either side) by what the sample lacked, and a little more, then retry.
        piece = np.clip(np.searchsorted(law.starts, t[bad], side="right") - 1, 0, len(law.pieces) - 1)
        pad = 3 * float(np.diff(s).max())
        lo_s, hi_s = law.knot_s[piece] - pad, law.knot_s[np.minimum(piece + 1, len(law.knot_s) - 1)] + pad
        for a_s, b_s, f in zip(lo_s, hi_s, factor[bad]):
            g = slice(np.searchsorted(s, a_s), np.searchsorted(s, b_s, side="right"))
            lower = float(np.clip(0.98 * f, 0.85, 0.97))
            scale[g] *= lower
            # the piece's own acceleration bound too (tangential overshoot): accelerations go with
            # the square of the path speed, so a speed lowered by `lower` is room lowered by its square
            room_scale[g] *= lower ** 2
        bad_s = ss[bad]
        if rounds >= max_rounds // 2:
            scale *= 0.95  # slow to converge locally: lower everywhere a little as well
        log.debug("timing round %d (%.3f s): samples beyond the speed cap / velocity / acceleration / jerk limits: %s, "
                  "near s in [%.4f, %.4f]", rounds, law.duration, counts, bad_s.min(), bad_s.max())
    raise TimingError(f"limits still exceeded after {max_rounds} rounds of lowering the velocity profile")
