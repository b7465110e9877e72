"""The dry-run preview: a meshcat scene with the robot (its URDF meshes through Pinocchio's
MeshcatVisualizer), the holder's supports and the spindle (body, and head at its compression) in
the task frame, animated along a trajectory; the demonstrated and the derived paths of the
spindle's body origin drawn as lines. ``static_html`` makes one self-contained page (meshes and
scripts inline) that works offline.

meshcat runs its own small server (a local subprocess bound to 127.0.0.1); nothing here opens a
browser.
"""

from __future__ import annotations

import logging

import numpy as np

from robot.collision import triangulate
from robot.placement import task_body_poses

log = logging.getLogger(__name__)

HOLDER_COLOR = 0xE07020   # orange: easy to find in a screenshot
BODY_COLOR = 0x2060D0
HEAD_COLOR = 0x20A040
DEMO_COLOR = 0xD02020
DERIVED_COLOR = 0x10B010


def prism_mesh(polygon: np.ndarray, thickness: float, sweep: np.ndarray | None = None):
    """(vertices (n, 3), faces (m, 3)) of a planar polygon (in its (u, v) plane) extruded along
    x by thickness [m], optionally shifted by sweep (2,) [m]."""
    poly = np.asarray(polygon, dtype=float) + (0 if sweep is None else sweep)
    n = len(poly)
    h = 0.5 * thickness
    verts = np.vstack([np.column_stack([np.full(n, -h), poly]), np.column_stack([np.full(n, h), poly])])
    tris = triangulate(poly)
    faces = [t[::-1] for t in tris] + [t + n for t in tris]
    for i in range(n):
        j = (i + 1) % n
        faces += [[i, j, j + n], [i, j + n, i + n]]
    return verts, np.array(faces, dtype=np.uint32)


def build_scene(vis, robot, task, positions: np.ndarray, rate_hz: float, paths: dict | None = None,
                fps: float = 30.0):
    """Fill meshcat Visualizer `vis`: robot, holder, spindle, paths, and an animation along
    `positions` (samples, trajectory joints) sampled at rate_hz [Hz], shown at fps [1/s]."""
    import meshcat.geometry as g
    import pinocchio as pin
    from meshcat.animation import Animation
    from pinocchio.visualize import MeshcatVisualizer

    viz = MeshcatVisualizer(robot.model, robot.collision_model, robot.visual_model)
    viz.initViewer(viewer=vis)
    viz.loadViewerModel(rootNodeName="robot")
    cfg = robot.config.collision
    placement = robot.placement
    vis["task"].set_transform(placement.task_frame)
    for s in task.supports:
        v, f = prism_mesh(s.polygon.vertices, cfg.support_thickness)
        vis["task"]["holder"][s.name].set_object(g.TriangularMeshGeometry(v, f),
                                                 g.MeshLambertMaterial(color=HOLDER_COLOR))
    v, f = prism_mesh(task.body.polygon.vertices, cfg.spindle_thickness)
    vis["task"]["spindle"]["body"].set_object(g.TriangularMeshGeometry(v, f), g.MeshLambertMaterial(color=BODY_COLOR))
    v, f = prism_mesh(task.head.polygon.vertices + task.head.origin, cfg.spindle_thickness * 0.9)
    vis["task"]["spindle"]["head"].set_object(g.TriangularMeshGeometry(v, f), g.MeshLambertMaterial(color=HEAD_COLOR))
    for name, (pts, color) in (paths or {}).items():
        pts = np.asarray(pts, dtype=float)
        if len(pts) < 2:
            continue
        xyz = np.column_stack([np.zeros(len(pts)), pts[:, 0], pts[:, 1]]).T.astype(np.float32)
        vis["task"]["paths"][name].set_object(g.Line(g.PointsGeometry(xyz), g.LineBasicMaterial(color=color)))
    q_cs, _ = robot.cspace(positions)
    body_T = task_body_poses(q_cs)
    axis = np.asarray(task.head.axis, dtype=float)
    step = max(int(round(rate_hz / fps)), 1)
    frames = list(range(0, len(positions), step))
    if frames[-1] != len(positions) - 1:
        frames.append(len(positions) - 1)
    anim = Animation(default_framerate=fps)
    data = robot.model.createData()
    gdata = pin.GeometryData(robot.visual_model)
    for n, k in enumerate(frames):
        qf = robot.full(positions[k])
        pin.forwardKinematics(robot.model, data, qf)
        pin.updateGeometryPlacements(robot.model, data, robot.visual_model, gdata)
        with anim.at_frame(vis, n) as frame:
            for i, go in enumerate(robot.visual_model.geometryObjects):
                frame[f"{viz.viewerVisualGroupName}/{go.name}"].set_transform(gdata.oMg[i].homogeneous)
            frame["task/spindle"].set_transform(body_T[k])
            head = np.eye(4)
            head[1:3, 3] = -q_cs[k, 3] * axis
            frame["task/spindle/head"].set_transform(head)
    vis.set_animation(anim, play=True, repetitions=0)
    # The first frame as the static pose (what a page shows before its animation runs).
    viz.display(robot.full(positions[0]))
    vis["task/spindle"].set_transform(body_T[0])
    # The camera: from the robot's right and a little above, looking at the middle between the
    # robot's base and the holder. meshcat's camera sits in "/Cameras/default/rotated", which is
    # y-up: a point (x, y, z) there is (x, z, -y) in the world.
    centre = placement.task_frame @ np.r_[0.0, task.support(task.support_names[0]).polygon.centroid, 1.0]
    target = 0.5 * centre[:3]
    cam = np.eye(4)
    cam[:3, 3] = target
    vis["/Cameras/default"].set_transform(cam)
    eye = np.array([0.7, -2.3, 0.7])
    vis["/Cameras/default/rotated/<object>"].set_property("position", [eye[0], eye[2], -eye[1]])
    return len(frames)
