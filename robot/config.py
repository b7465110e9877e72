"""Robot configuration: which arm, where the task stands, how the spindle is held, the limits.

One TOML file per robot under ``config/robots/`` (``panda.toml`` is the reference, and an
embedded copy is the default; ``ur5.toml`` is a 6-DoF arm whose bare flange gets its gripper
jaw, TCP frame and collision bodies from the ``[tool]`` table, robot.tool). Every table is
typed here; an unknown key or a value of the wrong shape is a ConfigError naming the file and
the key, never ignored; a value outside its range (check_robot_config: positive tolerances,
rates and thicknesses, shares in (0, 1], finite lists, a nonzero gripper scale, a tool's named
frames, jaw range and speed) a ConfigValueError naming the file, line, column, key and why.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pbd.errors import ConfigError
from pbd.tomlconfig import RangeCheck, load_config, typed_table


@dataclass(frozen=True)
class ModelConfig:
    """Where the kinematic model comes from.

    name: short robot name written into trajectories (e.g. "panda");
    example_robot_data: a model name for ``example_robot_data.load`` (used when urdf is empty);
    urdf: a URDF path (relative to the config file), package_dirs: where its meshes resolve;
    srdf: optional SRDF whose disabled pairs are removed from the self-collision check;
    tcp_frame: the tool frame that holds the spindle; arm_joints: the joints IK moves
    (default: every actuated joint except the gripper's).
    """

    name: str = "panda"
    example_robot_data: str = "panda"
    urdf: str = ""
    package_dirs: tuple[str, ...] = ()
    srdf: str = ""
    tcp_frame: str = "panda_hand_tcp"
    arm_joints: tuple[str, ...] = ()


@dataclass(frozen=True)
class GripperConfig:
    """The gripper joint that realises the head compression delta.

    joint: the commanded joint; mimic: joints that copy it (the Panda's second finger);
    position = offset + scale * delta: offset [m or rad], scale [(m or rad)/m].
    """

    joint: str = "panda_finger_joint1"
    mimic: tuple[str, ...] = ("panda_finger_joint2",)
    offset: float = 0.03
    scale: float = -0.5


@dataclass(frozen=True)
class ToolBody:
    """A collision body of a tool mounted by [tool] (the URDF does not know it).

    name: the geometry's name; shape: "box" (size = full x, y, z lengths [m]), "cylinder" or
    "capsule" (size = radius, length along its z axis [m]) or "sphere" (size = radius [m]);
    placement: T_flange_body (4x4, [m]), the body's centre and axes in the flange frame.
    """

    name: str
    shape: str
    size: tuple[float, ...]
    placement: np.ndarray


@dataclass(frozen=True)
class ToolConfig:
    """A tool the robot's model lacks (an arm with a bare flange): a prismatic gripper joint,
    a TCP frame and collision bodies, added to the model by robot.tool. Empty flange: no tool.

    flange: the model's frame the tool is bolted to; tcp_frame: the name of the added TCP frame,
    tcp: T_flange_tcp (4x4, [m]); joint: the name of the added prismatic joint (the gripper jaw,
    sliding along `axis` (3,) of the TCP frame), lower / upper [m] and velocity [m/s] its
    limits; body: the name of the body frame the collision bodies hang from (name it in
    [collision].grasp_links); bodies: the tool's collision bodies (ToolBody), each also drawn
    in the preview.
    """

    flange: str = ""
    tcp_frame: str = ""
    tcp: np.ndarray = field(default_factory=lambda: np.eye(4))
    joint: str = ""
    axis: tuple[float, ...] = (0.0, 1.0, 0.0)
    lower: float = 0.0
    upper: float = 0.0
    velocity: float = 0.0
    body: str = ""
    bodies: tuple[ToolBody, ...] = ()


@dataclass(frozen=True)
class PlacementConfig:
    """Where the task is: task_frame = T_world_task (4x4, [m]); grasp = T_body_tcp (4x4, [m])."""

    task_frame: np.ndarray = field(default_factory=lambda: np.eye(4))
    grasp: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass(frozen=True)
class LimitsConfig:
    """Motion limits.

    speed_factor: scales the URDF's joint velocity limits (0, 1];
    acceleration, jerk: per trajectory joint (arm joints, then the gripper) [rad/s^2, rad/s^3 or m/..];
    joint_margin: kept from every position limit [rad or m] (gripper_margin for the gripper);
    contact_speed: TCP speed limit while the spindle is in or near contact [m/s];
    contact_angular_speed: spindle rotation rate limit then [rad/s];
    contact_distance: a C-space point whose spindle is within this of a support counts as in
    contact [m]; reduced_speed: TCP speed limit everywhere in reduced-speed mode [m/s].
    """

    speed_factor: float = 1.0
    acceleration: tuple[float, ...] = ()
    jerk: tuple[float, ...] = ()
    joint_margin: float = 0.05
    gripper_margin: float = 0.001
    contact_speed: float = 0.05
    contact_angular_speed: float = 0.5
    contact_distance: float = 0.005
    reduced_speed: float = 0.25


@dataclass(frozen=True)
class IKConfig:
    """Inverse kinematics.

    posture: preferred arm configuration [rad] (null-space task, and the first seed);
    position_tolerance [m], angle_tolerance [rad]: convergence; max_iterations per waypoint;
    damping: Levenberg-Marquardt damping [m^2]; posture_gain: null-space pull per waypoint [-];
    min_manipulability: Yoshikawa measure sqrt(det(J J^T)) below which a waypoint counts as
    too close to a singularity [-]; max_joint_step: largest joint change allowed between
    successive waypoints [rad]; waypoint_spacing: the C-space path is resampled at most this far
    apart (C-space metric) before IK [m]; path_tolerance: how far the smoothed path (corners
    rounded so the arm need not stop at each) may leave the plan's polyline [m, C-space metric];
    restarts: random restarts for the first waypoint.
    """

    posture: tuple[float, ...] = ()
    position_tolerance: float = 1e-9
    angle_tolerance: float = 1e-8
    max_iterations: int = 60
    damping: float = 1e-8
    posture_gain: float = 0.002
    min_manipulability: float = 0.01
    max_joint_step: float = 0.05
    waypoint_spacing: float = 0.0005
    path_tolerance: float = 0.0001
    restarts: int = 20


@dataclass(frozen=True)
class CollisionConfig:
    """Collision bodies and margins.

    support_thickness, spindle_thickness: the planar polygons extruded symmetrically about the
    task plane by these [m]; margin: least clearance allowed between the robot (and the
    spindle) and the supports [m]; self_margin: between robot links [m]; grasp_links: links
    allowed to touch the spindle (the hand and fingers); check_stride: clearance distances
    are computed at every n-th waypoint (collisions are checked at every one).
    """

    support_thickness: float = 0.02
    spindle_thickness: float = 0.022
    margin: float = 0.005
    self_margin: float = 0.0
    grasp_links: tuple[str, ...] = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
    check_stride: int = 10


@dataclass(frozen=True)
class TimingConfig:
    """Time-parameterisation: rate_hz [Hz] control rate; acceleration_margin (0, 1]: the
    fraction of the acceleration limits the motion is planned with (every sample is then checked
    against the full limits); knot_interval: the longest Ruckig piece of the time law [s]."""

    rate_hz: float = 500.0
    acceleration_margin: float = 0.95
    knot_interval: float = 0.01


@dataclass(frozen=True)
class ComplianceConfig:
    """How the arm holds the spindle in contact (pbd.verify): its Cartesian stiffness at the TCP in
    the task plane, between the commanded and the actual spindle pose, and the contact force that
    stops it.

    translation [N/m]: along y and z; rotation [N*m/rad]: about the task plane's normal;
    force_limit [N]: a contact force beyond it is a jam (the arm's collision reflex stops there);
    seat_placement [m], seat_angle [deg]: the holder placement error (+- in y and z, +- about the
    seat rebate floor's centre) that the trajectory's end is pressed to seat through
    (pbd.plan.seating); both 0, the default for a config that does not say: no press;
    source: where the figures come from, in words (reports quote it).
    """

    translation: float = 3000.0
    rotation: float = 100.0
    force_limit: float = 10.0
    seat_placement: float = 0.0
    seat_angle: float = 0.0
    source: str = "stated"


@dataclass(frozen=True)
class RobotConfig:
    source: str
    model: ModelConfig
    gripper: GripperConfig
    placement: PlacementConfig
    limits: LimitsConfig
    ik: IKConfig
    collision: CollisionConfig
    timing: TimingConfig
    base_dir: Path = Path(".")
    tool: ToolConfig = field(default_factory=ToolConfig)
    compliance: ComplianceConfig = field(default_factory=ComplianceConfig)

    def resolve(self, path: str) -> Path:
        """A path from the config, relative to the config file's directory."""
        p = Path(path)
        return p if p.is_absolute() else self.base_dir / p


def _matrix(value, where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: not a 4x4 matrix of numbers") from None
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ConfigError(f"{where}: expected a finite 4x4 matrix, got shape {m.shape}")
    r = m[:3, :3]
    if not np.allclose(m[3], [0, 0, 0, 1]) or not np.allclose(r.T @ r, np.eye(3), atol=1e-6) \
            or np.linalg.det(r) < 0:
        raise ConfigError(f"{where}: not a rigid transform (rotation not orthonormal or bottom row not 0 0 0 1)")
    return m


TOOL_SHAPES = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}  # shape -> how many sizes [m]


def _tool_bodies(value, where: str) -> tuple[ToolBody, ...]:
    """[[tool.bodies]]: a list of tables, each a ToolBody."""
    if not isinstance(value, list):
        raise ConfigError(f"{where}: expected a list of tables ([[tool.bodies]])")
    out = []
    for i, item in enumerate(value):
        here = f"{where}[{i}]"
        if not isinstance(item, dict) or set(item) != {"name", "shape", "size", "placement"}:
            raise ConfigError(f"{here}: a tool body needs exactly name, shape, size and placement")
        shape, size = item["shape"], item["size"]
        if shape not in TOOL_SHAPES:
            raise ConfigError(f"{here}.shape: {shape!r} is none of {', '.join(TOOL_SHAPES)}")
        ok = isinstance(size, list) and len(size) == TOOL_SHAPES[shape] and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0 for v in size)
        if not ok:
            raise ConfigError(f"{here}.size: a {shape} needs {TOOL_SHAPES[shape]} positive length(s) [m], got {size!r}")
        if not isinstance(item["name"], str) or not item["name"].strip():
            raise ConfigError(f"{here}.name: a tool body needs a name (a string)")
        out.append(ToolBody(item["name"], shape, tuple(float(v) for v in size), _matrix(item["placement"], f"{here}.placement")))
    return tuple(out)


def robot_config_from_dict(data: dict, source: str = "<memory>", base_dir: Path = Path(".")) -> RobotConfig:
    known = {"robot", "gripper", "placement", "limits", "ik", "collision", "timing", "tool", "compliance"}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {', '.join(sorted(unknown))}")
    cfg = RobotConfig(
        source=source,
        model=typed_table(ModelConfig, data.get("robot", {}), f"{source}: [robot]"),
        gripper=typed_table(GripperConfig, data.get("gripper", {}), f"{source}: [gripper]"),
        placement=typed_table(PlacementConfig, data.get("placement", {}), f"{source}: [placement]",
                         {"task_frame": _matrix, "grasp": _matrix}),
        limits=typed_table(LimitsConfig, data.get("limits", {}), f"{source}: [limits]"),
        ik=typed_table(IKConfig, data.get("ik", {}), f"{source}: [ik]"),
        collision=typed_table(CollisionConfig, data.get("collision", {}), f"{source}: [collision]"),
        timing=typed_table(TimingConfig, data.get("timing", {}), f"{source}: [timing]"),
        base_dir=base_dir,
        tool=typed_table(ToolConfig, data.get("tool", {}), f"{source}: [tool]", {"tcp": _matrix, "bodies": _tool_bodies}),
        compliance=typed_table(ComplianceConfig, data.get("compliance", {}), f"{source}: [compliance]"),
    )
    return check_robot_config(cfg)


def _numbers(c: RangeCheck, key: str, values: tuple, low: float | None, reason: str) -> None:
    """Every entry of a list a finite number (above `low` where given)."""
    ok = all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and (low is None or v > low)
             for v in values)
    c.require(key, list(values), ok, reason)


def _names(c: RangeCheck, obj, *keys: str) -> None:
    for key in keys:
        values = getattr(obj, key)
        c.require(key, list(values), all(isinstance(v, str) and v for v in values), "must list names (strings)")


def _check_tool(c: RangeCheck, cfg: RobotConfig) -> None:
    """A [tool] with a flange names its frames and joint, and its jaw has a range and a speed."""
    tool = cfg.tool
    if not tool.flange:
        return
    for key in ("tcp_frame", "joint", "body"):
        c.require(key, getattr(tool, key), bool(getattr(tool, key).strip()), "a tool on a flange needs it named")
    _numbers(c, "axis", tool.axis, None, "must be a direction (3 finite numbers)")
    c.require("axis", list(tool.axis), len(tool.axis) == 3 and float(np.linalg.norm(tool.axis)) > 0,
              "must be a nonzero direction of 3 numbers")
    c.require("upper", tool.upper, tool.upper > tool.lower, f"must be above lower = {tool.lower:g} m")
    c.positive(tool, "velocity", unit="m/s")
    c.require("joint", tool.joint, tool.joint == cfg.gripper.joint, "must be the [gripper] joint (the jaw that follows delta)")


def check_robot_config(cfg: RobotConfig) -> RobotConfig:
    """cfg, every value in its range; else ConfigValueError (ConfigError) naming table, key, value, why."""
    src = cfg.source
    m = RangeCheck(src, "robot")
    m.require("name", cfg.model.name, bool(cfg.model.name.strip()), "the robot needs a name (written into trajectories)")
    m.require("tcp_frame", cfg.model.tcp_frame, bool(cfg.model.tcp_frame.strip()), "names no frame")
    m.require("example_robot_data", cfg.model.example_robot_data, bool(cfg.model.urdf or cfg.model.example_robot_data),
              "with no urdf, an example-robot-data model is needed")
    _names(m, cfg.model, "package_dirs", "arm_joints")
    g = RangeCheck(src, "gripper")
    g.require("joint", cfg.gripper.joint, bool(cfg.gripper.joint.strip()), "names no joint")
    _names(g, cfg.gripper, "mimic")
    g.require("scale", cfg.gripper.scale, cfg.gripper.scale != 0, "must be nonzero (the gripper would not follow delta)")
    lim = RangeCheck(src, "limits")
    lim.share(cfg.limits, "speed_factor")
    lim.positive(cfg.limits, "contact_speed", "reduced_speed", unit="m/s")
    lim.positive(cfg.limits, "contact_angular_speed", unit="rad/s")
    lim.at_least(cfg.limits, 0.0, "joint_margin", "gripper_margin", "contact_distance")
    for key in ("acceleration", "jerk"):
        values = getattr(cfg.limits, key)
        lim.require(key, list(values), len(values) > 0, "must list a positive limit per joint (arm joints, then gripper)")
        _numbers(lim, key, values, 0.0, "must list a positive limit per joint (arm joints, then gripper)")
    ik = RangeCheck(src, "ik")
    _numbers(ik, "posture", cfg.ik.posture, None, "must list a finite angle [rad] per arm joint")
    ik.positive(cfg.ik, "position_tolerance", "waypoint_spacing", "path_tolerance", unit="m")
    ik.positive(cfg.ik, "angle_tolerance", "max_joint_step", unit="rad")
    ik.at_least(cfg.ik, 1, "max_iterations")
    ik.at_least(cfg.ik, 0, "restarts")
    ik.at_least(cfg.ik, 0.0, "damping", "posture_gain", "min_manipulability")
    col = RangeCheck(src, "collision")
    col.positive(cfg.collision, "support_thickness", "spindle_thickness", unit="m")
    col.at_least(cfg.collision, 0.0, "margin", "self_margin")
    col.at_least(cfg.collision, 1, "check_stride")
    _names(col, cfg.collision, "grasp_links")
    _check_tool(RangeCheck(src, "tool"), cfg)
    t = RangeCheck(src, "timing")
    t.positive(cfg.timing, "rate_hz", unit="Hz")
    t.positive(cfg.timing, "knot_interval", unit="s")
    t.share(cfg.timing, "acceleration_margin")
    t.require("knot_interval", cfg.timing.knot_interval, cfg.timing.knot_interval * cfg.timing.rate_hz >= 1,
              f"a Ruckig piece shorter than a control cycle ({1 / cfg.timing.rate_hz:g} s)")
    k = RangeCheck(src, "compliance")
    for key, unit in (("translation", "N/m"), ("rotation", "N*m/rad"), ("force_limit", "N")):
        v = getattr(cfg.compliance, key)
        k.require(key, v, bool(np.isfinite(v) and v > 0), f"must be a finite number > 0 {unit}")
    for key, unit, top in (("seat_placement", "m", 0.01), ("seat_angle", "deg", 10.0)):
        v = getattr(cfg.compliance, key)
        k.require(key, v, bool(np.isfinite(v) and 0 <= v <= top), f"must be a finite number from 0 to {top:g} {unit}")
    return cfg


def load_robot_config(path: str | Path) -> RobotConfig:
    """Read a robot TOML file (see config/robots/panda.toml)."""
    path = Path(path)
    return load_config(path, "robot config", lambda data: robot_config_from_dict(data, str(path), path.resolve().parent))


def default_robot_path() -> Path:
    """The embedded copy of config/robots/panda.toml."""
    return Path(__file__).resolve().parent / "data" / "panda.toml"


def embedded_robot_path(name: str) -> Path | None:
    """The embedded robot config whose file is named after the robot (robot/data/<name>.toml:
    "panda", "ur5"), so that a trajectory's sidecar robot name finds its arm wherever the
    command runs; None when no embedded config has that name."""
    for path in sorted((Path(__file__).resolve().parent / "data").glob("*.toml")):
        if path.stem == name:
            return path
    return None


def load_default_robot() -> RobotConfig:
    return load_robot_config(default_robot_path())
