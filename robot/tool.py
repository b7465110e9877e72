"""A tool the robot's model lacks, mounted on its flange: a prismatic gripper jaw, a TCP frame
and collision bodies (robot.config.ToolConfig, the ``[tool]`` table).

An arm sold with a bare flange (the UR5 of example-robot-data) has no joint to carry the
spindle head's compression ``delta``. The jaw is added to the Pinocchio model as a prismatic
joint (axis in the TCP frame, limits [m] and speed [m/s] from the config) whose parent is the
flange's joint, placed at the TCP; so the gripper is a trajectory joint like the Panda's finger
(``gripper = offset + scale * delta``, ../shared/spec/formats.md) and is commanded through its
own drive. The jaw carries no geometry: the tool's collision bodies hang from a body frame
fixed to the flange and are sized to enclose the jaws over their whole stroke (a conservative
envelope, as the spindle's head is swept over its compression in robot.collision). They are
checked against the supports, against the spindle unless the body frame is a grasp link, and
against every robot link not on the flange's own joint (the links the URDF's own end-effector
body is checked against); they are drawn in the preview too. Units: m, rad.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin

from pbd.errors import ConfigError
from robot.config import RobotConfig, ToolBody

TOOL_COLOR = np.array([0.35, 0.35, 0.38, 1.0])  # RGBA: a dark grey gripper in the preview


def tool_shape(body: ToolBody) -> coal.CollisionGeometry:
    """The coal geometry of a tool body (sizes [m]; cylinder and capsule along their z axis)."""
    size = body.size
    if body.shape == "box":
        return coal.Box(*size)
    if body.shape == "cylinder":
        return coal.Cylinder(size[0], size[1])
    if body.shape == "capsule":
        return coal.Capsule(size[0], size[1])
    return coal.Sphere(size[0])


def _add_jaw(model: pin.Model, config: RobotConfig, flange: pin.Frame) -> None:
    """The prismatic jaw joint and the TCP frame at T_flange_tcp, both on the flange's joint."""
    tool = config.tool
    joint_tcp = flange.placement * pin.SE3(tool.tcp)
    axis = np.asarray(tool.axis, dtype=float)
    jid = model.addJoint(flange.parentJoint, pin.JointModelPrismaticUnaligned(axis / np.linalg.norm(axis)), joint_tcp,
                         tool.joint, np.array([100.0]), np.array([tool.velocity]), np.array([tool.lower]),
                         np.array([tool.upper]))
    model.appendBodyToJoint(jid, pin.Inertia.Zero(), pin.SE3.Identity())
    model.addJointFrame(jid)
    model.addFrame(pin.Frame(tool.tcp_frame, flange.parentJoint, model.getFrameId(flange.name), joint_tcp,
                             pin.FrameType.OP_FRAME), False)


def _add_bodies(model: pin.Model, geometry: pin.GeometryModel, config: RobotConfig, flange: pin.Frame,
                pairs: bool) -> None:
    """The tool's bodies on the body frame at the flange; with pairs, each paired with every
    robot geometry not on the flange's joint (self-collision)."""
    tool = config.tool
    fid = model.getFrameId(tool.body) if model.existFrame(tool.body) else \
        model.addFrame(pin.Frame(tool.body, flange.parentJoint, model.getFrameId(flange.name), flange.placement,
                                 pin.FrameType.BODY), False)
    others = [k for k, g in enumerate(geometry.geometryObjects) if g.parentJoint != flange.parentJoint]
    for body in tool.bodies:
        obj = pin.GeometryObject(f"{tool.body}_{body.name}", flange.parentJoint, fid,
                                 flange.placement * pin.SE3(body.placement), tool_shape(body))
        obj.meshColor = TOOL_COLOR
        k = geometry.addGeometryObject(obj)
        if pairs:
            for other in others:
                geometry.addCollisionPair(pin.CollisionPair(other, k))


def mount_tool(model: pin.Model, collision: pin.GeometryModel, visual: pin.GeometryModel, config: RobotConfig) -> None:
    """Add config's [tool] to the model (in place): the jaw joint, the TCP frame, the body frame
    and its bodies in the collision model (with their self-collision pairs) and the visual one.
    Nothing when [tool] names no flange."""
    tool = config.tool
    if not tool.flange:
        return
    if not model.existFrame(tool.flange):
        raise ConfigError(f"{config.source}: [tool].flange {tool.flange!r} is not a frame of the model")
    for name in (tool.joint, tool.tcp_frame):
        if model.existFrame(name) or model.existJointName(name):
            raise ConfigError(f"{config.source}: [tool] adds {name!r}, but the model has it already")
    flange = model.frames[model.getFrameId(tool.flange)].copy()
    _add_jaw(model, config, flange)
    _add_bodies(model, collision, config, flange, pairs=True)
    _add_bodies(model, visual, config, flange, pairs=False)
