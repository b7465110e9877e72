"""Inverse kinematics of the TCP on SE(3): damped least squares with a null-space posture task.

For a target pose T_des the error is ``e = log6(T(q)^-1 T_des)`` (linear [m]; angular [rad], in
the TCP frame), its Jacobian ``de/dq = -Jlog6(T_des^-1 T(q)) J_tcp(q)`` (J_tcp in the TCP frame).
A step is the Levenberg-Marquardt solution of ``J dq = -e`` plus the posture pull projected
into the null space of J, clipped to the joint limits less their margin. Along a path every
waypoint starts from the previous solution, so consecutive solutions stay on one branch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from robot.kinematics import RobotModel

log = logging.getLogger(__name__)

# The Levenberg-Marquardt damping grows with the error, so that far from the solution the steps
# stay short: lambda = ik.damping + DAMPING_GROWTH * |e|^2, with |e|^2 the squared norm of the
# 6-vector error taken as numbers (linear part in m, angular part in rad; lambda is added to
# J J^T, in the same units).
DAMPING_GROWTH = 1e-4
TRUST_REGION = 0.5  # [rad] a step moves no joint further than this (larger steps are scaled down)


@dataclass
class IKResult:
    """q_arm: arm joint positions [rad]; position_error [m] and angle_error [rad] of the TCP;
    iterations used; converged: both errors within tolerance."""

    q_arm: np.ndarray
    position_error: float
    angle_error: float
    iterations: int
    converged: bool


class IKSolver:
    """Damped-least-squares IK for the arm joints of a RobotModel (the gripper is not moved)."""

    def __init__(self, robot: RobotModel):
        self.robot = robot
        self.cfg = robot.config.ik
        n = len(robot.arm_joints)
        self.lo = robot.lower[:n] + robot.margin[:n]
        self.hi = robot.upper[:n] - robot.margin[:n]
        self._q = pin.neutral(robot.model)
        self._idx = robot.idx_q[:n]
        self._vidx = robot.arm_idx_v

    def _pose(self, q_arm: np.ndarray) -> pin.SE3:
        r = self.robot
        self._q[self._idx] = q_arm
        pin.computeJointJacobians(r.model, r.data, self._q)
        return pin.updateFramePlacement(r.model, r.data, r.tcp_frame_id)

    def error(self, q_arm: np.ndarray, T_des: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
        """(e (6,), de/dq (6, n_arm)) at arm configuration q_arm for target T_des."""
        T = self._pose(q_arm)
        iMd = T.actInv(T_des)
        e = pin.log6(iMd).vector
        J = pin.getFrameJacobian(self.robot.model, self.robot.data, self.robot.tcp_frame_id, pin.LOCAL)[:, self._vidx]
        return e, -pin.Jlog6(iMd.inverse()) @ J

    def solve(self, T_des: pin.SE3, seed: np.ndarray, max_iterations: int | None = None) -> IKResult:
        """Solve for T_des from seed (n_arm,) [rad]."""
        cfg = self.cfg
        q = np.clip(np.asarray(seed, dtype=float), self.lo, self.hi)
        eye = np.eye(6)
        iters = max_iterations or cfg.max_iterations
        for it in range(iters + 1):
            e, Je = self.error(q, T_des)
            ep, ea = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            # The first step always carries the posture pull, and only the first: the redundant
            # joint then drifts by the same small amount per waypoint, not by however many
            # iterations a waypoint happened to need (that would make the joint path jitter).
            if it > 0 and ep <= cfg.position_tolerance and ea <= cfg.angle_tolerance:
                return IKResult(q, ep, ea, it, True)
            if it == iters:
                break
            lam = cfg.damping + DAMPING_GROWTH * float(e @ e)
            A = Je @ Je.T + lam * eye
            pinv = Je.T @ np.linalg.inv(A)
            dq = -pinv @ e
            if it == 0:
                dq += (np.eye(len(q)) - pinv @ Je) @ (cfg.posture_gain * (self.robot.posture - q))
            step = float(np.abs(dq).max())
            if step > TRUST_REGION:
                dq *= TRUST_REGION / step
            q = np.clip(q + dq, self.lo, self.hi)
        return IKResult(q, ep, ea, iters, False)

    def solve_first(self, T_des: pin.SE3, rng: np.random.Generator) -> IKResult:
        """The first waypoint: from the posture, then random restarts; the converged solution
        closest to the posture wins."""
        best = self.solve(T_des, self.robot.posture, max_iterations=4 * self.cfg.max_iterations)
        if best.converged:
            return best
        candidates = []
        for _ in range(self.cfg.restarts):
            seed = rng.uniform(self.lo, self.hi)
            res = self.solve(T_des, seed, max_iterations=4 * self.cfg.max_iterations)
            if res.converged:
                candidates.append(res)
            elif res.position_error < best.position_error:
                best = res
        if candidates:
            return min(candidates, key=lambda r: float(np.linalg.norm(r.q_arm - self.robot.posture)))
        return best
