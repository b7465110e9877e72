"""Collision bodies and checks: robot links (the URDF's collision model), the supports and the
held spindle, as coal geometry in one Pinocchio GeometryModel.

The task's planar polygons are extruded symmetrically about the task plane. A support polygon
need not be convex (the rebates), so it is cut into triangles (ear clipping) and each triangle
becomes a convex prism; the spindle's head is swept over its whole compression range, so the
spindle's bodies are fixed to the TCP whatever ``delta`` is (a conservative envelope).

Pairs checked: the URDF's self-collision pairs (less the SRDF's disabled ones), every robot
geometry against every support piece, and the spindle against every robot geometry except the
grasping links. The spindle against the supports is the task itself and is checked in C-space
by the task model, not here.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from pbd.task.geometry import TaskGeometry
from robot.kinematics import RobotModel


def triangulate(polygon: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple counter-clockwise polygon (n, 2) -> (n - 2, 3) vertex indices."""
    pts = np.asarray(polygon, dtype=float)
    idx = list(range(len(pts)))
    tris = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(idx) > 3:
        guard += 1
        if guard > 10 * len(pts) ** 2:
            raise ValueError("polygon could not be triangulated (not simple or not counter-clockwise)")
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = pts[i0], pts[i1], pts[i2]
            if cross(a, b, c) <= 1e-15:
                continue  # reflex or degenerate corner: not an ear
            others = [j for j in idx if j not in (i0, i1, i2)]
            inside = False
            for j in others:
                p = pts[j]
                if cross(a, b, p) >= -1e-15 and cross(b, c, p) >= -1e-15 and cross(c, a, p) >= -1e-15:
                    inside = True
                    break
            if not inside:
                tris.append((i0, i1, i2))
                idx.pop(k)
                break
        else:
            raise ValueError("polygon could not be triangulated (no ear found)")
    tris.append(tuple(idx))
    return np.array(tris, dtype=int)


def _convex(points: np.ndarray) -> coal.ConvexBase:
    v = coal.StdVec_Vec3s()
    for p in np.asarray(points, dtype=float):
        v.append(p)
    return coal.Convex.convexHull(v, False, None)


def prisms(polygon: np.ndarray, thickness: float, sweep: np.ndarray | None = None) -> list[np.ndarray]:
    """Convex pieces (each (k, 3) points, x across the plane) of a planar polygon (n, 2) extruded
    to `thickness` [m] about the plane; `sweep` (2,) [m] also sweeps each piece along that offset."""
    out = []
    for tri in triangulate(polygon):
        p2 = np.asarray(polygon, dtype=float)[tri]
        if sweep is not None:
            p2 = np.vstack([p2, p2 + sweep])
        h = 0.5 * thickness
        out.append(np.vstack([np.column_stack([np.full(len(p2), -h), p2]), np.column_stack([np.full(len(p2), h), p2])]))
    return out


@dataclass
class Collision:
    """A pair found in collision (or closer than its margin): the two geometry names."""

    first: str
    second: str

    def __str__(self) -> str:
        return f"{self.first} against {self.second}"


class CollisionChecker:
    """Robot self-collision, robot against supports, spindle against robot, at configurations."""

    def __init__(self, robot: RobotModel, task: TaskGeometry):
        self.robot = robot
        cfg = robot.config.collision
        gm = pin.GeometryModel()
        robot_ids = []
        for g in robot.collision_model.geometryObjects:
            robot_ids.append(gm.addGeometryObject(pin.GeometryObject(g)))
        self_pairs = [(p.first, p.second) for p in robot.collision_model.collisionPairs]
        placement = robot.placement
        world_task = pin.SE3(placement.task_frame)
        support_ids = []
        for s in task.supports:
            for k, pts in enumerate(prisms(s.polygon.vertices, cfg.support_thickness)):
                obj = pin.GeometryObject(f"support_{s.name}_{k}", 0, 0, world_task, _convex(pts))
                support_ids.append(gm.addGeometryObject(obj))
        tcp = robot.model.frames[robot.tcp_frame_id]
        joint_tcp = tcp.placement
        tcp_body = pin.SE3(np.linalg.inv(placement.grasp))
        spindle_ids = []
        pieces = prisms(task.body.polygon.vertices, cfg.spindle_thickness)
        head = task.head
        head_poly = head.polygon.vertices + head.origin
        pieces += prisms(head_poly, cfg.spindle_thickness, sweep=-head.delta_max * np.asarray(head.axis))
        for k, pts in enumerate(pieces):
            obj = pin.GeometryObject(f"spindle_{k}", tcp.parentJoint, robot.tcp_frame_id, joint_tcp * tcp_body,
                                     _convex(pts))
            spindle_ids.append(gm.addGeometryObject(obj))
        frames = robot.model.frames
        grasp_links = set(cfg.grasp_links)
        self.env_pairs = []
        for i in robot_ids:
            for j in support_ids:
                self.env_pairs.append((i, j))
            link = frames[gm.geometryObjects[i].parentFrame].name
            if link not in grasp_links:
                for j in spindle_ids:
                    self.env_pairs.append((i, j))
        for a, b in self_pairs:
            gm.addCollisionPair(pin.CollisionPair(a, b))
        n_self = len(gm.collisionPairs)
        for a, b in self.env_pairs:
            gm.addCollisionPair(pin.CollisionPair(a, b))
        self.geometry_model = gm
        self.geometry_data = pin.GeometryData(gm)
        for k, req in enumerate(self.geometry_data.collisionRequests):
            req.security_margin = cfg.self_margin if k < n_self else cfg.margin
        self.n_self = n_self
        self.env_pair_indices = np.arange(n_self, len(gm.collisionPairs))
        self._data = robot.model.createData()

    def _update(self, q: np.ndarray) -> None:
        pin.forwardKinematics(self.robot.model, self._data, self.robot.full(q))
        pin.updateGeometryPlacements(self.robot.model, self._data, self.geometry_model, self.geometry_data)

    def collisions(self, q: np.ndarray) -> list[Collision]:
        """Pairs in collision (or within their margin) at trajectory vector q; [] when free."""
        self._update(q)
        gm, gd = self.geometry_model, self.geometry_data
        if not pin.computeCollisions(gm, gd, True):
            return []
        pin.computeCollisions(gm, gd, False)
        out = []
        for k, res in enumerate(gd.collisionResults):
            if res.isCollision():
                p = gm.collisionPairs[k]
                out.append(Collision(gm.geometryObjects[p.first].name, gm.geometryObjects[p.second].name))
        return out

    def clearance(self, q: np.ndarray) -> tuple[float, str]:
        """Least distance between the robot (and the spindle) and the supports or the spindle and
        the robot at q [m] (negative: penetration), with the pair that realises it."""
        self._update(q)
        gm, gd = self.geometry_model, self.geometry_data
        best, which = np.inf, ""
        for k in self.env_pair_indices:
            d = pin.computeDistance(gm, gd, int(k)).min_distance
            if d < best:
                p = gm.collisionPairs[int(k)]
                best, which = d, f"{gm.geometryObjects[p.first].name} / {gm.geometryObjects[p.second].name}"
        return float(best), which
