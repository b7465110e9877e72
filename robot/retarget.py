"""Retargeting: a C-space plan becomes a joint trajectory of the arm holding the spindle.

Steps: resample the C-space command path (at most ``ik.waypoint_spacing`` apart in the task's
C-space metric, every corner kept), map every waypoint through the kinematic contract to a TCP
pose and a gripper position, solve IK warm-started along the path, reject the first waypoint
that is unreachable, jumps branch, comes too near a singularity or collides, then
time-parameterise (robot.timing) and measure what came out (deviation from the commanded path by
forward kinematics, peaks against limits by finite differences, clearance, manipulability). The
resampling and smoothing of the command path is :mod:`pbd.plan.path_smoothing`.

Given the goal formation, the command ends pressed into it (:mod:`pbd.plan.seating`, through
the robot config's ``[compliance]`` stiffness and placement tolerance, ``seat_placement`` and
``seat_angle``): one more point past the plan's last, so that the arm's stiffness presses the
spindle home on a holder mounted off its model. The commanded path
is then the plan and that press; the deviation is measured against it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field

import numpy as np
import pinocchio as pin

from pbd.errors import RetargetError
from pbd.plan.path_smoothing import path_deviation, smooth_path
from pbd.plan.seating import pushes, with_press
from pbd.verify.campaign import seating_of
from pbd.task.clearance import clearance
from pbd.task.geometry import TaskGeometry
from robot.collision import CollisionChecker
from robot.ik import IKSolver
from robot.kinematics import RobotModel
from robot.timing import JointLimits, JointPath, TimedPath, finite_difference_peaks, time_parameterise

log = logging.getLogger(__name__)


@dataclass
class RetargetReport:
    """What retargeting produced, all measured on the written samples.

    duration [s]; peak_velocity / peak_acceleration / peak_jerk: per joint, the largest
    finite-difference value at the control rate as a fraction of its limit; max_position_deviation
    [m] and max_angle_deviation [rad]: sampled trajectory (forward kinematics) vs the commanded path
    (the plan and its seating press);
    max_out_of_plane [m]: the body origin's distance from the task plane; min_clearance [m] and
    clearance_pair; min_manipulability [-]; ik_position_error [m] and ik_angle_error [rad]: the
    worst waypoint; max_joint_step [rad] between successive waypoints; waypoints; samples;
    in_contact: the fraction of waypoints under the contact speed limit; rounds: profile rounds;
    seat_forces: each support's push [N] at the press on the holder as modelled (empty: not
    pressed); seat_margin [N]: the press's least margin over the config's placement tolerance
    (every goal contact within the seat rule's gap, every support under the jam limit; first
    order, pbd.plan.seating); seat_press_offset: the
    press in C-space (dy, dz [m], dtheta [rad], 0).
    """

    duration: float
    rate_hz: float
    samples: int
    waypoints: int
    joints: list
    peak_velocity: list
    peak_acceleration: list
    peak_jerk: list
    max_position_deviation: float
    max_angle_deviation: float
    max_out_of_plane: float
    min_clearance: float
    clearance_pair: str
    min_manipulability: float
    ik_position_error: float
    ik_angle_error: float
    max_joint_step: float
    in_contact: float
    mode: str
    rounds: int
    seat_forces: dict = field(default_factory=dict)
    seat_margin: float = 0.0
    seat_press_offset: list = field(default_factory=lambda: [0.0] * 4)

    def to_dict(self) -> dict:
        return asdict(self)

    def lines(self) -> list[str]:
        def worst(fr):
            k = int(np.argmax(fr))
            return f"{max(fr):.2f} ({self.joints[k]})"

        return [
            f"duration {self.duration:.2f} s, {self.samples} samples at {self.rate_hz:g} Hz, "
            f"{self.waypoints} waypoints ({100 * self.in_contact:.0f} % under the contact speed limit), mode {self.mode}",
            f"peaks as fractions of the limits: velocity {worst(self.peak_velocity)}, acceleration "
            f"{worst(self.peak_acceleration)}, jerk {worst(self.peak_jerk)}",
            f"deviation from the plan and its seating press: {1e3 * self.max_position_deviation:.3f} mm, "
            f"{math.degrees(self.max_angle_deviation):.3f} deg (out of plane {1e3 * self.max_out_of_plane:.4f} mm)",
            f"IK worst waypoint {1e3 * self.ik_position_error:.5f} mm, {math.degrees(self.ik_angle_error):.5f} deg; "
            f"largest joint step {self.max_joint_step:.4f} rad",
            f"min clearance {1e3 * self.min_clearance:.1f} mm ({self.clearance_pair}); "
            f"min manipulability {self.min_manipulability:.4f}",
        ] + ([f"ends pressed into its goal formation, pushing {pushes(self.seat_forces)} "
              f"(dy {1e3 * self.seat_press_offset[0]:.2f} mm, dz {1e3 * self.seat_press_offset[1]:.2f} mm, "
              f"dtheta {math.degrees(self.seat_press_offset[2]):.3f} deg past the plan's end); over the placement "
              f"tolerance a margin of {self.seat_margin:.2f} N"] if self.seat_forces else [])


@dataclass
class Retargeted:
    """joints: trajectory joint names; timed: the sampled trajectory; waypoints (m, 4): the
    resampled C-space path; Q (m, n_joints): its IK solutions; report."""

    joints: list
    timed: TimedPath
    waypoints: np.ndarray
    Q: np.ndarray
    report: RetargetReport


def contact_mask(task: TaskGeometry, q: np.ndarray, distance: float) -> np.ndarray:
    """Whether the spindle at each C-space point (m, 4) is within distance [m] of a support
    (nominal geometry): the stretch that moves at the contact speed."""
    c = clearance(task, q)
    return c.overlap.any(axis=-1) | (c.distance.min(axis=-1) <= distance)


def solve_waypoints(robot: RobotModel, waypoints: np.ndarray, progress=None) -> tuple[np.ndarray, dict]:
    """IK for every C-space waypoint (m, 4), warm-started along the path -> (Q (m, n_joints), figures).

    Raises RetargetError at the first waypoint that is unreachable, outside the gripper's range,
    jumps branch or comes too near a singularity."""
    cfg = robot.config.ik
    ik = IKSolver(robot)
    T = robot.placement.tcp_poses(waypoints)
    grip = robot.placement.gripper_positions(waypoints)
    g_lo, g_hi = robot.lower[-1] + robot.margin[-1], robot.upper[-1] - robot.margin[-1]
    bad = np.flatnonzero((grip < g_lo) | (grip > g_hi))
    if len(bad):
        k = int(bad[0])
        raise RetargetError(k, waypoints[k], f"gripper {robot.gripper_joint} would need {grip[k]:.4f}, outside "
                                             f"[{g_lo:.4f}, {g_hi:.4f}] (limits less the margin)")
    m = len(waypoints)
    Q = np.empty((m, robot.n_joints))
    pos_err, ang_err, manip = np.empty(m), np.empty(m), np.empty(m)
    rng = np.random.default_rng(0)
    q = None
    for k in range(m):
        target = pin.SE3(T[k])
        res = ik.solve_first(target, rng) if q is None else ik.solve(target, q)
        if not res.converged:
            p = T[k][:3, 3]
            raise RetargetError(k, waypoints[k], f"unreachable: TCP target ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m in "
                                                 f"the robot base, IK residual {1e3 * res.position_error:.2f} mm / "
                                                 f"{math.degrees(res.angle_error):.2f} deg")
        if q is not None:
            step = np.abs(res.q_arm - q)
            j = int(np.argmax(step))
            if step[j] > cfg.max_joint_step:
                raise RetargetError(k, waypoints[k], f"{robot.arm_joints[j]} jumps {step[j]:.3f} rad from the previous "
                                                     f"waypoint (> {cfg.max_joint_step} rad: another IK branch)")
        q = res.q_arm
        Q[k, :-1], Q[k, -1] = q, grip[k]
        pos_err[k], ang_err[k] = res.position_error, res.angle_error
        manip[k] = robot.manipulability(Q[k])
        if manip[k] < cfg.min_manipulability:
            raise RetargetError(k, waypoints[k], f"too close to a singularity: manipulability {manip[k]:.4f} < "
                                                 f"{cfg.min_manipulability}")
        if progress and k % 500 == 0:
            progress(k, m)
    steps = np.abs(np.diff(Q[:, :-1], axis=0))
    return Q, {"position_error": float(pos_err.max()), "angle_error": float(ang_err.max()),
               "min_manipulability": float(manip.min()), "max_joint_step": float(steps.max(initial=0.0))}


def check_collisions(checker: CollisionChecker, waypoints: np.ndarray, Q: np.ndarray, stride: int) -> tuple[float, str]:
    """Collision check at every waypoint (RetargetError at the first), clearance at every
    stride-th and the last -> (min clearance [m], its pair)."""
    margin = checker.robot.config.collision.margin
    for k, q in enumerate(Q):
        hits = checker.collisions(q)
        if hits:
            raise RetargetError(k, waypoints[k], f"collision: {hits[0]} (clearance below the {1e3 * margin:g} mm margin)"
                                + (f", and {len(hits) - 1} more pair(s)" if len(hits) > 1 else ""))
    best, pair = np.inf, ""
    for k in sorted(set(range(0, len(Q), max(stride, 1))) | {len(Q) - 1}):
        d, which = checker.clearance(Q[k])
        if d < best:
            best, pair = d, which
    return best, pair


def speed_caps(robot: RobotModel, task: TaskGeometry, waypoints: np.ndarray, s: np.ndarray,
               reduced_speed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Path-speed caps sdot <= cap [m/s] per waypoint from the TCP and rotation speed limits ->
    (cap, in_contact mask)."""
    lim = robot.config.limits
    p = robot.placement.tcp_poses(waypoints)[:, :3, 3]
    if len(s) > 1:
        dp = np.linalg.norm(np.gradient(p, s, axis=0), axis=1)
        dth = np.abs(np.gradient(waypoints[:, 2], s))
    else:
        dp = dth = np.zeros(len(s))
    contact = contact_mask(task, waypoints, lim.contact_distance)
    with np.errstate(divide="ignore"):
        cap = np.full(len(s), np.inf)
        cap = np.where(contact, np.minimum(lim.contact_speed / dp, lim.contact_angular_speed / dth), cap)
        if reduced_speed:
            cap = np.minimum(cap, lim.reduced_speed / dp)
    # A cap applies to the stretch on both sides of a waypoint: take the lower neighbour; and
    # plan at 98 % of it, so that the TCP speed measured between samples stays under the limit.
    cap = np.minimum(cap, np.minimum(np.r_[cap[1:], cap[-1]], np.r_[cap[0], cap[:-1]]))
    return 0.98 * cap, contact


def tcp_speed_check(robot: RobotModel, task: TaskGeometry, s: np.ndarray, contact: np.ndarray, reduced_speed: bool):
    """The TCP speed limits measured on the samples themselves (forward kinematics, finite
    differences at the control rate): per sample the factor (<= 1) its speed must shrink by."""
    lim = robot.config.limits
    rate = robot.config.timing.rate_hz

    def check(P: np.ndarray, ss: np.ndarray) -> np.ndarray:
        p = robot.tcp_poses(P)[:, :3, 3]
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) * rate
        speed = np.maximum(np.r_[v, 0.0], np.r_[0.0, v])  # each sample's neighbouring intervals
        near = np.interp(ss, s, contact.astype(float)) > 0
        limit = np.where(near, lim.contact_speed, np.inf)
        if reduced_speed:
            limit = np.minimum(limit, lim.reduced_speed)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(speed > limit, limit / speed * (1 - 1e-9), 1.0)

    return check


def check_press(press, compliance, plan_command: np.ndarray) -> None:
    """A RetargetError (at the plan's last point) if the seating press would push a support to
    the jam limit on the holder as modelled: the sum of its contacts' forces [N] against
    ``compliance.force_limit`` [N]."""
    forces = press.support_forces
    worst = max(forces, key=forces.get, default=None)
    if worst is not None and forces[worst] >= compliance.force_limit:
        raise RetargetError(len(plan_command) - 1, plan_command[-1],
                            f"the seating press into {press.formation} pushes {worst} with {forces[worst]:.1f} N, "
                            f"not under the jam limit {compliance.force_limit:g} N (narrow [compliance] "
                            f"seat_placement and seat_angle)")


def retarget(plan_command: np.ndarray, task: TaskGeometry, robot: RobotModel, reduced_speed: bool = False,
             checker: CollisionChecker | None = None, progress=None, goal: str | None = None) -> Retargeted:
    """Map a C-space command path (n, 4) onto the robot, pressed at its end into the goal
    formation ``goal`` (a label; None: not pressed); raises RetargetError at the first bad waypoint."""
    cfg = robot.config
    weights = task.metric_weights
    command, press = with_press(plan_command, task, goal, seating_of(cfg.compliance))
    check_press(press, cfg.compliance, plan_command)
    waypoints, s = smooth_path(command, cfg.ik.path_tolerance, cfg.ik.waypoint_spacing, weights)
    if len(waypoints) < 2:
        raise RetargetError(0, waypoints[0], "the command path has no length: nothing to retarget")
    Q, ik_fig = solve_waypoints(robot, waypoints, progress)
    checker = checker or CollisionChecker(robot, task)
    min_clear, pair = check_collisions(checker, waypoints, Q, cfg.collision.check_stride)
    cap, contact = speed_caps(robot, task, waypoints, s, reduced_speed)
    limits = JointLimits(robot.velocity, robot.acceleration, robot.jerk)
    path = JointPath(s, Q)
    timed = time_parameterise(path, limits, cap, cfg.timing.rate_hz, cfg.timing.acceleration_margin,
                              cfg.timing.knot_interval, check=tcp_speed_check(robot, task, s, contact, reduced_speed))
    q_back, off_plane = robot.cspace(timed.positions)
    dpos, dang = path_deviation(command, q_back, weights)
    fv, fa, fj = finite_difference_peaks(timed.positions, cfg.timing.rate_hz)
    report = RetargetReport(
        duration=timed.duration, rate_hz=cfg.timing.rate_hz, samples=len(timed.t), waypoints=len(waypoints),
        joints=list(robot.joints),
        peak_velocity=(fv.max(axis=0) / robot.velocity).tolist(),
        peak_acceleration=(fa.max(axis=0) / robot.acceleration).tolist() if len(fa) else [0.0] * robot.n_joints,
        peak_jerk=(fj.max(axis=0) / robot.jerk).tolist() if len(fj) else [0.0] * robot.n_joints,
        max_position_deviation=float(dpos.max()), max_angle_deviation=float(dang.max()),
        max_out_of_plane=float(np.abs(off_plane[:, 0]).max()),
        min_clearance=float(min_clear), clearance_pair=pair,
        min_manipulability=ik_fig["min_manipulability"], ik_position_error=ik_fig["position_error"],
        ik_angle_error=ik_fig["angle_error"], max_joint_step=ik_fig["max_joint_step"],
        in_contact=float(contact.mean()), mode="reduced-speed" if reduced_speed else "normal", rounds=timed.rounds,
        seat_forces=press.support_forces if press.pressing else {}, seat_margin=press.margin if press.pressing else 0.0,
        seat_press_offset=press.offset.tolist())
    return Retargeted(list(robot.joints), timed, waypoints, Q, report)
