"""The manipulator's Pinocchio model: joints, limits, TCP forward kinematics and Jacobians.

The model comes from example-robot-data (default: the Franka Panda) or from any URDF with its
package directories; an arm with a bare flange gets its gripper jaw, TCP frame and tool bodies
from the config's [tool] table (robot.tool). Trajectory joints are the arm joints followed by the gripper joint; the
gripper's mimic joints (the Panda's second finger) copy it in every full configuration.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from pbd.errors import ConfigError
from robot.config import RobotConfig
from robot.placement import TaskPlacement
from robot.tool import mount_tool

log = logging.getLogger(__name__)


@dataclass
class LoadedModel:
    model: pin.Model
    collision_model: pin.GeometryModel
    visual_model: pin.GeometryModel
    urdf: str          # the URDF file, or the example-robot-data name it came from
    srdf: str


def load_pinocchio(config: RobotConfig) -> LoadedModel:
    """Build the Pinocchio model, collision model and visual model a robot config names."""
    m = config.model
    if m.urdf:
        urdf = config.resolve(m.urdf)
        if not urdf.is_file():
            raise ConfigError(f"{config.source}: [robot].urdf {urdf} not found")
        dirs = [str(config.resolve(d)) for d in m.package_dirs] or [str(urdf.parent)]
        try:
            model, collision, visual = pin.buildModelsFromUrdf(str(urdf), dirs)
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(f"{config.source}: cannot load URDF {urdf}: {exc}") from None
        collision.addAllCollisionPairs()
        srdf = str(config.resolve(m.srdf)) if m.srdf else ""
        if srdf:
            pin.removeCollisionPairs(model, collision, srdf)
        return LoadedModel(model, collision, visual, str(urdf), srdf)
    import example_robot_data

    try:
        wrapper = example_robot_data.load(m.example_robot_data)
    except (ValueError, KeyError, ImportError) as exc:
        raise ConfigError(f"{config.source}: example-robot-data has no robot {m.example_robot_data!r} ({exc})") from None
    # example-robot-data already removed the SRDF's disabled pairs from the collision model.
    return LoadedModel(wrapper.model, wrapper.collision_model, wrapper.visual_model, m.example_robot_data, "")


class RobotModel:
    """Kinematics of the arm holding the spindle.

    joints: trajectory joint names (arm joints, then the gripper joint); all positions in the
    trajectory order are "trajectory vectors" (n_joints,), full Pinocchio configurations are
    (model.nq,). Limits: lower/upper [rad or m], velocity [rad/s or m/s] scaled by the speed
    factor, acceleration and jerk from the config.
    """

    def __init__(self, config: RobotConfig):
        self.config = config
        loaded = load_pinocchio(config)
        mount_tool(loaded.model, loaded.collision_model, loaded.visual_model, config)
        self.model, self.collision_model, self.visual_model = loaded.model, loaded.collision_model, loaded.visual_model
        self.urdf, self.srdf = loaded.urdf, loaded.srdf
        self.data = self.model.createData()
        model = self.model
        if not model.existFrame(config.model.tcp_frame):
            raise ConfigError(f"{config.source}: [robot].tcp_frame {config.model.tcp_frame!r} is not a frame of the model")
        self.tcp_frame_id = model.getFrameId(config.model.tcp_frame)
        names = list(model.names)[1:]
        gripper = config.gripper.joint
        for j in (gripper, *config.gripper.mimic):
            if j not in names:
                raise ConfigError(f"{config.source}: [gripper] joint {j!r} is not a joint of the model")
        arm = list(config.model.arm_joints) or [n for n in names if n != gripper and n not in config.gripper.mimic]
        for j in arm:
            if j not in names:
                raise ConfigError(f"{config.source}: [robot].arm_joints names {j!r}, not a joint of the model")
            if model.joints[model.getJointId(j)].nq != 1:
                raise ConfigError(f"{config.source}: arm joint {j!r} is not a 1-DoF joint")
        self.arm_joints = arm
        self.gripper_joint = gripper
        self.joints = arm + [gripper]
        ids = [model.getJointId(j) for j in self.joints]
        self.idx_q = np.array([model.joints[i].idx_q for i in ids])
        self.idx_v = np.array([model.joints[i].idx_v for i in ids])
        self.arm_idx_v = self.idx_v[:-1]
        self.mimic_idx_q = np.array([model.joints[model.getJointId(j)].idx_q for j in config.gripper.mimic], dtype=int)
        self.lower = model.lowerPositionLimit[self.idx_q].copy()
        self.upper = model.upperPositionLimit[self.idx_q].copy()
        lim = config.limits
        self.margin = np.array([lim.joint_margin] * len(arm) + [lim.gripper_margin])
        self.velocity = model.velocityLimit[self.idx_v] * lim.speed_factor
        n = len(self.joints)
        self.acceleration = np.asarray(lim.acceleration, dtype=float)
        self.jerk = np.asarray(lim.jerk, dtype=float)
        for key, values in (("acceleration", self.acceleration), ("jerk", self.jerk)):
            if values.shape != (n,):
                raise ConfigError(f"{config.source}: limits.{key} has {values.size} values, the robot has {n} "
                                  f"trajectory joints ({', '.join(self.joints)})")
        if np.any(self.velocity <= 0) or not np.all(np.isfinite(self.velocity)):
            raise ConfigError(f"{config.source}: the URDF has no usable velocity limit for some joint")
        if np.any(self.upper - self.lower <= 2 * self.margin):
            raise ConfigError(f"{config.source}: joint margin leaves no range for some joint")
        p = config.placement
        self.placement = TaskPlacement(p.task_frame, p.grasp, config.gripper.offset, config.gripper.scale)
        posture = np.asarray(config.ik.posture, dtype=float)
        if posture.size == 0:
            posture = 0.5 * (self.lower[:-1] + self.upper[:-1])
        if posture.shape != (len(arm),):
            raise ConfigError(f"{config.source}: ik.posture has {posture.size} values for {len(arm)} arm joints")
        self.posture = posture

    # -- configurations ------------------------------------------------------------------------

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    def full(self, q: np.ndarray) -> np.ndarray:
        """Full Pinocchio configuration (nq,) from a trajectory vector (n_joints,)."""
        out = pin.neutral(self.model)
        out[self.idx_q] = q
        out[self.mimic_idx_q] = q[-1]
        return out

    def within_limits(self, q: np.ndarray, margin: bool = True) -> np.ndarray:
        """Per joint, whether q (..., n_joints) is inside the position limits (less the margin)."""
        m = self.margin if margin else 0.0
        return (q >= self.lower + m - 1e-12) & (q <= self.upper - m + 1e-12)

    # -- kinematics ------------------------------------------------------------------------------

    def tcp_pose(self, q: np.ndarray) -> pin.SE3:
        """T_world_tcp for a trajectory vector q."""
        qf = self.full(q)
        pin.framesForwardKinematics(self.model, self.data, qf)
        return self.data.oMf[self.tcp_frame_id].copy()

    def tcp_poses(self, Q: np.ndarray) -> np.ndarray:
        """T_world_tcp (n, 4, 4) for trajectory vectors Q (n, n_joints)."""
        out = np.empty((len(Q), 4, 4))
        for i, q in enumerate(Q):
            out[i] = self.tcp_pose(q).homogeneous
        return out

    def tcp_jacobian(self, q: np.ndarray, frame=pin.LOCAL) -> np.ndarray:
        """The TCP's 6 x n_joints Jacobian (linear; angular) in `frame` for trajectory vector q."""
        qf = self.full(q)
        J = pin.computeFrameJacobian(self.model, self.data, qf, self.tcp_frame_id, frame)
        return J[:, self.idx_v]

    def manipulability(self, q: np.ndarray) -> float:
        """Yoshikawa manipulability sqrt(det(J J^T)) of the arm's TCP Jacobian (gripper excluded) [-]."""
        J = self.tcp_jacobian(q)[:, :-1]
        return float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0)))

    def cspace(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics back to C-space: (q (n, 4), out_of_plane (n, 2)) for Q (n, n_joints)."""
        return self.placement.cspace(self.tcp_poses(Q), Q[:, -1])
