"""Drive configuration: the bus, the drive family and its timing, the streamer's safety
settings, and per joint the drive it maps to (``config/drives/*.toml``).

Unit conventions: joint values in the robot's units (rad, or m for the gripper finger); a
drive's own units are ``motor = direction * scale * joint + offset`` (encoder counts for CiA 402,
motor radians for MIT-mode actuators).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.bus import BusConfig
from pbd.errors import ConfigError
from pbd.tomlconfig import load_toml, typed_table


@dataclass(frozen=True)
class JointDrive:
    """One joint's drive: node_id on the bus; direction +1/-1; scale [motor units per joint
    unit]; offset [motor units]; lower/upper [joint units]; velocity, acceleration, jerk limits
    [joint units / s^n]; following_error_window [joint units]: the drive faults beyond it for
    longer than ProtocolConfig.following_error_time."""

    name: str
    node_id: int
    direction: int = 1
    scale: float = 1.0
    offset: float = 0.0
    lower: float = -np.inf
    upper: float = np.inf
    velocity: float = 1.0
    acceleration: float = 10.0
    jerk: float = 1000.0
    following_error_window: float = 0.02

    def to_motor(self, joint: np.ndarray | float) -> np.ndarray | float:
        return self.direction * self.scale * np.asarray(joint) + self.offset

    def to_joint(self, motor: np.ndarray | float) -> np.ndarray | float:
        return (np.asarray(motor) - self.offset) / (self.direction * self.scale)


@dataclass(frozen=True)
class MITRanges:
    """An MIT-mode actuator's packing ranges: position +-p_max [rad], velocity +-v_max [rad/s],
    torque +-t_max [N m], kp in [0, kp_max] [N m/rad], kd in [0, kd_max] [N m s/rad]."""

    p_max: float = 12.5
    v_max: float = 30.0
    t_max: float = 10.0
    kp_max: float = 500.0
    kd_max: float = 5.0


@dataclass(frozen=True)
class ProtocolConfig:
    """family: "cia402" or "mit" (a registered protocol name); rate_hz: the cycle rate [Hz];
    master_node_id: the master's own CANopen id (its heartbeat); heartbeat_period [s]: the
    master's and the drives' heartbeat producer period; heartbeat_timeout [s]: consumers fault
    when a heartbeat is older; command_timeout [s]: a drive quick-stops when no setpoint came for
    that long; following_error_time [s]; reply_window: the share of the cycle (0 < it < 1)
    within which a drive's answer to a cycle's frames is on the bus, counted from when they
    were handed to the bus (so it covers their time on the wire too): the streamer pairs an
    answer with a setpoint by its time on that ground (StreamResult.answered), and the virtual
    drives do not answer later; MIT: model (a name for logs), kp, kd (free motion),
    contact_kp, contact_kd (lower stiffness in contact segments), stop_kd (damping of a quick stop)."""

    family: str = "cia402"
    rate_hz: float = 250.0
    master_node_id: int = 0x7F
    heartbeat_period: float = 0.02
    heartbeat_timeout: float = 0.1
    command_timeout: float = 0.05
    following_error_time: float = 0.01
    reply_window: float = 0.75
    model: str = ""
    kp: float = 100.0
    kd: float = 2.0
    contact_kp: float = 30.0
    contact_kd: float = 1.0
    stop_kd: float = 3.0
    mit: MITRanges = field(default_factory=MITRanges)


@dataclass(frozen=True)
class StreamConfig:
    """feedback_timeout_cycles: missing feedback for this many cycles (and periods) stops the motion;
    deadline_miss_limit: this many late cycles in a row is a protective stop; late_factor: a
    cycle counts as late when it starts this many periods after its deadline; path_tolerance
    [joint units]: commanded vs measured beyond this stops the motion; start_tolerance [joint
    units]: the first trajectory point may differ this much from the measured position;
    approach_speed: share of the limits an approach move uses; rest_velocity [joint units/s]
    and rest_cycles: at rest when every joint moves slower for that many cycles; spin [s]: the
    loop sleeps until this long before a deadline, then spins; realtime_priority: if > 0, the
    streaming thread asks for SCHED_FIFO at this priority (Linux; needs CAP_SYS_NICE or root, and
    says so when refused)."""

    feedback_timeout_cycles: int = 3
    deadline_miss_limit: int = 5
    late_factor: float = 1.0
    path_tolerance: float = 0.03
    start_tolerance: float = 0.005
    approach_speed: float = 0.1
    rest_velocity: float = 0.002
    rest_cycles: int = 5
    spin: float = 0.0005
    contact_distance: float = 0.005
    realtime_priority: int = 0


@dataclass(frozen=True)
class DrivesConfig:
    source: str
    bus: BusConfig
    protocol: ProtocolConfig
    stream: StreamConfig
    joints: tuple[JointDrive, ...]

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    def limits(self, key: str) -> np.ndarray:
        return np.array([getattr(j, key) for j in self.joints], dtype=float)


def drives_config_from_dict(data: dict, source: str = "<memory>") -> DrivesConfig:
    unknown = set(data) - {"bus", "protocol", "stream", "joints"}
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {', '.join(sorted(unknown))}")
    bus = typed_table(BusConfig, data.get("bus", {}), f"{source}: [bus]")
    proto = typed_table(ProtocolConfig, data.get("protocol", {}), f"{source}: [protocol]",
                   {"mit": lambda v, w: typed_table(MITRanges, v, w)})
    stream = typed_table(StreamConfig, data.get("stream", {}), f"{source}: [stream]")
    joints = []
    for i, j in enumerate(data.get("joints", [])):
        where = f"{source}: [[joints]] #{i + 1}"
        if "name" not in j or "node_id" not in j:
            raise ConfigError(f"{where}: needs name and node_id")
        jd = typed_table(JointDrive, j, where)
        if not isinstance(jd.name, str) or isinstance(jd.node_id, bool) or not isinstance(jd.node_id, int):
            raise ConfigError(f"{where}: name must be a string and node_id an integer")
        if jd.direction not in (1, -1) or not (jd.scale > 0 and np.isfinite(jd.scale)):
            raise ConfigError(f"{where} ({jd.name}): direction must be 1 or -1 and scale > 0")
        if not (1 <= jd.node_id <= 127):
            raise ConfigError(f"{where} ({jd.name}): node_id {jd.node_id} outside 1..127")
        if not (jd.lower < jd.upper) or min(jd.velocity, jd.acceleration, jd.jerk, jd.following_error_window) <= 0:
            raise ConfigError(f"{where} ({jd.name}): limits must have lower < upper and positive rates")
        joints.append(jd)
    if not joints:
        raise ConfigError(f"{source}: no [[joints]]")
    ids = [j.node_id for j in joints]
    if len(set(ids)) != len(ids) or proto.master_node_id in ids:
        raise ConfigError(f"{source}: node ids must be unique (and differ from the master's {proto.master_node_id})")
    if not (proto.rate_hz > 0 and 0 < bus.max_load <= 1):
        raise ConfigError(f"{source}: protocol.rate_hz must be > 0 and bus.max_load in (0, 1]")
    if not (0 < proto.reply_window < 1):
        raise ConfigError(f"{source}: protocol.reply_window {proto.reply_window} must be a share of "
                          f"the cycle, in (0, 1)")
    return DrivesConfig(source, bus, proto, stream, tuple(joints))


def load_drives_config(path: str | Path) -> DrivesConfig:
    path = Path(path)
    return drives_config_from_dict(load_toml(path, "drives config"), str(path))


def default_drives_path(family: str = "cia402") -> Path:
    return Path(__file__).resolve().parent / "data" / f"panda_{family}.toml"
