"""The kinematic contract between C-space and the robot (../shared/spec/formats.md, trajectory).

- the task plane is the y-z plane of ``task_frame``; the spindle body pose in the task frame is a
  rotation of ``theta`` about the task x axis and a translation ``(0, y, z)``;
- ``T_world_tcp = task_frame * T_task_body(y, z, theta) * grasp``;
- gripper joint position ``= offset + scale * delta``.

Pure numpy, vectorised over waypoints; no robot model needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def task_body_poses(q: np.ndarray) -> np.ndarray:
    """T_task_body for C-space points q (..., 4) = (y [m], z [m], theta [rad], delta [m]) -> (..., 4, 4)."""
    q = np.asarray(q, dtype=float)
    c, s = np.cos(q[..., 2]), np.sin(q[..., 2])
    T = np.zeros(q.shape[:-1] + (4, 4))
    T[..., 0, 0] = 1.0
    T[..., 1, 1], T[..., 1, 2] = c, -s
    T[..., 2, 1], T[..., 2, 2] = s, c
    T[..., 1, 3], T[..., 2, 3] = q[..., 0], q[..., 1]
    T[..., 3, 3] = 1.0
    return T


@dataclass(frozen=True)
class TaskPlacement:
    """Where the task stands and how the spindle is held.

    task_frame: T_world_task (4, 4) [m]; grasp: T_body_tcp (4, 4) [m];
    gripper_offset [m or rad] and gripper_scale [(m or rad)/m]: gripper = offset + scale * delta.
    """

    task_frame: np.ndarray
    grasp: np.ndarray
    gripper_offset: float
    gripper_scale: float

    def tcp_poses(self, q: np.ndarray) -> np.ndarray:
        """T_world_tcp (..., 4, 4) for C-space points q (..., 4)."""
        return self.task_frame @ task_body_poses(q) @ self.grasp

    def gripper_positions(self, q: np.ndarray) -> np.ndarray:
        """Gripper joint positions (...,) for C-space points q (..., 4)."""
        return self.gripper_offset + self.gripper_scale * np.asarray(q, dtype=float)[..., 3]

    def cspace(self, T_world_tcp: np.ndarray, gripper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Back from TCP poses (..., 4, 4) and gripper positions (...,) to C-space.

        Returns (q (..., 4), out_of_plane (..., 2)): out_of_plane holds how far the pose leaves
        the task's planar motion: the body origin's task-x offset [m] and the tilt of the body's
        x axis away from the task x axis [rad]; both are 0 for a pose the contract produced.
        """
        T_task_body = np.linalg.inv(self.task_frame) @ np.asarray(T_world_tcp) @ np.linalg.inv(self.grasp)
        R = T_task_body[..., :3, :3]
        theta = np.arctan2(R[..., 2, 1], R[..., 1, 1])
        delta = (np.asarray(gripper, dtype=float) - self.gripper_offset) / self.gripper_scale
        q = np.stack([T_task_body[..., 1, 3], T_task_body[..., 2, 3], theta, delta], axis=-1)
        tilt = np.arccos(np.clip(R[..., 0, 0], -1.0, 1.0))
        return q, np.stack([T_task_body[..., 0, 3], tilt], axis=-1)
