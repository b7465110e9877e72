"""Drive configuration: the bus, the drive family and its timing, the streamer's safety
settings, and per joint the drive it maps to (``config/drives/*.toml``).

Unit conventions: joint values in the robot's units (rad, or m for the gripper finger); a
drive's own units are ``motor = direction * scale * joint + offset`` (encoder counts for CiA 402,
motor radians for MIT-mode actuators).

Loading checks types (pbd.tomlconfig.typed_table), then every value's range
(check_drives_config): bit rates, rates, times, shares, node ids (CANopen 1..127, unique, the
master's too), limits (finite, lower < upper, positive velocity, acceleration, jerk), direction
+-1, scale > 0, upper bounds of the watchdogs (so that none is set so loose it never fires:
command, heartbeat and feedback timeouts, deadline misses, path, start and following-error
tolerances; see COMMAND_TIMEOUT_MAX and the comment above it), the family against the protocol
registry (drivers.protocol), and what the family itself needs (FAMILY_CHECKS: CiA 402 millisecond fields and 32-bit counts, MIT packing ranges).
A value outside its range is a ConfigValueError naming the file, the line and column, the key
and why.

A CiA 402 joint may name its drive's EDS file (``eds`` in its [[joints]] table, or in [protocol]
for every joint; a relative path is taken from the config file's directory): loading reads and
checks it (drivers.cia402.eds; a break is an EdsError naming the object, the file and the key's
file:line:col), and takes the joint's scale from the file's factor group where it gives one
(position units per shaft revolution over the joint's units_per_revolution). A scale in the
config that disagrees with the file's (beyond SCALE_AGREEMENT) is a ConfigValueError; with no
scaling in the file the config's scale stands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from drivers.bus import BusConfig
from drivers.errors import EdsError
from pbd.errors import ConfigError
from pbd.tomlconfig import RangeCheck, load_config, read_text, typed_table, value_position


@dataclass(frozen=True)
class JointDrive:
    """One joint's drive: node_id on the bus; direction +1/-1; scale [motor units per joint
    unit]; offset [motor units]; lower/upper [joint units]; velocity, acceleration, jerk limits
    [joint units / s^n]; following_error_window [joint units]: the drive faults beyond it for
    longer than ProtocolConfig.following_error_time; eds: the drive's EDS file ("" for the
    built-in CiA 402 dictionary; absolute once loaded); units_per_revolution [joint units per
    revolution of the drive's driving shaft]: turns an EDS's factor group into scale (2 pi rad
    for a revolute joint, a screw's lead in m for a linear one)."""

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
    eds: str = ""
    units_per_revolution: float = 2 * math.pi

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
    drives do not answer later; eds: the EDS file of every joint's drive that names none of its
    own ("": the built-in dictionary; CiA 402 only); MIT: model (a name for logs), kp, kd (free motion),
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
    eds: str = ""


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


# Ranges of the values (check_drives_config); each break is a ConfigValueError naming the file, the
# table, the key and why. CANopen: node ids 1..127; times written to a drive's object dictionary
# in whole milliseconds into 16 bits (heartbeats, following-error time) must lie in 1..65535 ms;
# positions in encoder counts into 32 bits. Bit rates: ISO 11898 nominal at most 1 Mbit/s; the CAN
# FD data phase from the nominal rate to 12 Mbit/s (what transceivers offer).
MAX_NOMINAL_BITRATE = 1_000_000
MAX_DATA_BITRATE = 12_000_000
CANOPEN_IDS = range(1, 128)
MS16 = (0.001, 65.535)  # [s]
INT32 = 2 ** 31

# Upper bounds of the watchdogs, so that none can be set so loose it never fires (each a
# ConfigValueError at its file:line:col). Joint units are rad, or m for the gripper finger.
# - command_timeout <= 0.25 s: a drive left without setpoints holds or quick-stops within a
#   quarter second (what CiA 402 drives offer as a communication timeout);
# - heartbeat_timeout <= 1 s and <= 10 heartbeat periods: a consumer that lets ten heartbeats go
#   missing watches nothing;
# - feedback_timeout_cycles and deadline_miss_limit cycles, and late_factor periods, each <=
#   command_timeout: the master notices lost feedback, late cycles and a late cycle before the
#   drives' own timeout would have stopped them (the master stops, not the drives' fallback);
# - path_tolerance <= 0.5 rad (29 deg) and below the smallest joint's range (upper - lower): a
#   wider one cannot tell one end of that joint's travel from the other;
# - start_tolerance <= path_tolerance: a start the path watchdog would stop at is no start;
# - a joint's following_error_window <= 0.5 and <= a quarter of its own range.
COMMAND_TIMEOUT_MAX = 0.25  # [s]
HEARTBEAT_TIMEOUT_MAX = 1.0  # [s]
HEARTBEAT_PERIODS_MAX = 10
TOLERANCE_MAX = 0.5  # [rad or m] path_tolerance, following_error_window
WINDOW_RANGE_SHARE = 0.25  # following_error_window at most this share of the joint's range


def _check_bus(cfg: DrivesConfig) -> None:
    b, c = cfg.bus, RangeCheck(cfg.source, "bus")
    c.require("interface", b.interface, bool(b.interface.strip()), "names no python-can interface")
    c.require("bitrate", b.bitrate, 0 < b.bitrate <= MAX_NOMINAL_BITRATE,
              f"the nominal bit rate must be in 1..{MAX_NOMINAL_BITRATE} bit/s")
    if b.fd:
        c.require("data_bitrate", b.data_bitrate, b.bitrate <= b.data_bitrate <= MAX_DATA_BITRATE,
                  f"the CAN FD data bit rate must be in {b.bitrate}..{MAX_DATA_BITRATE} bit/s (from the nominal rate)")
    c.share(b, "max_load")


def _check_protocol(cfg: DrivesConfig) -> None:
    from drivers.protocol import families  # drivers.protocol imports this module

    p, c = cfg.protocol, RangeCheck(cfg.source, "protocol")
    known = families()
    c.require("family", p.family, p.family in known, f"no such drive family (known: {', '.join(known)})")
    c.positive(p, "rate_hz", unit="Hz")
    period = 1.0 / p.rate_hz
    c.require("master_node_id", p.master_node_id, p.master_node_id in CANOPEN_IDS, "a CANopen node id is 1..127")
    taken = {j.node_id: j.name for j in cfg.joints}
    c.require("master_node_id", p.master_node_id, p.master_node_id not in taken,
              f"is the node id of {taken.get(p.master_node_id)}")
    c.positive(p, "heartbeat_period", "heartbeat_timeout", "command_timeout", "following_error_time", unit="s")
    c.require("heartbeat_period", p.heartbeat_period, p.heartbeat_period >= period,
              f"heartbeats more often than the cycles ({period:g} s at {p.rate_hz:g} Hz) load the bus beyond "
              f"the planned bus load")
    c.require("heartbeat_timeout", p.heartbeat_timeout, p.heartbeat_timeout > p.heartbeat_period,
              f"must exceed heartbeat_period {p.heartbeat_period:g} s, else consumers fault between two heartbeats")
    c.require("command_timeout", p.command_timeout, p.command_timeout >= 2 * period,
              f"must be at least two cycles ({2 * period:g} s at {p.rate_hz:g} Hz), else drives stop between setpoints")
    c.require("command_timeout", p.command_timeout, p.command_timeout <= COMMAND_TIMEOUT_MAX,
              f"must be at most {COMMAND_TIMEOUT_MAX:g} s: drives left without setpoints longer are not watched")
    c.require("heartbeat_timeout", p.heartbeat_timeout, p.heartbeat_timeout <= HEARTBEAT_TIMEOUT_MAX,
              f"must be at most {HEARTBEAT_TIMEOUT_MAX:g} s, else a lost master or drive goes unnoticed that long")
    c.require("heartbeat_timeout", p.heartbeat_timeout, p.heartbeat_timeout <= HEARTBEAT_PERIODS_MAX * p.heartbeat_period,
              f"must be at most {HEARTBEAT_PERIODS_MAX} heartbeat periods "
              f"({HEARTBEAT_PERIODS_MAX * p.heartbeat_period:g} s): ten missed heartbeats watch nothing")
    c.require("reply_window", p.reply_window, 0 < p.reply_window < 1, "a share of the cycle must be in (0, 1)")
    c.at_least(p, 0.0, "kp", "kd", "contact_kp", "contact_kd", "stop_kd")
    RangeCheck(cfg.source, "protocol.mit").positive(p.mit, "p_max", "v_max", "t_max", "kp_max", "kd_max")
    family_checks(p.family)(cfg)


def _check_stream(cfg: DrivesConfig) -> None:
    s, c = cfg.stream, RangeCheck(cfg.source, "stream")
    c.at_least(s, 1, "feedback_timeout_cycles", "deadline_miss_limit", "rest_cycles")
    c.positive(s, "late_factor", "path_tolerance", "start_tolerance", "rest_velocity")
    c.at_least(s, 0.0, "spin", "contact_distance")
    c.share(s, "approach_speed")
    period = 1.0 / cfg.protocol.rate_hz
    timeout = cfg.protocol.command_timeout
    for key, what in (("feedback_timeout_cycles", "cycles of lost feedback"),
                      ("deadline_miss_limit", "late cycles in a row"), ("late_factor", "periods late")):
        v = getattr(s, key)
        c.require(key, v, v * period <= timeout + 1e-12,
                  f"{v:g} {what} are {v * period:g} s at {cfg.protocol.rate_hz:g} Hz, beyond [protocol] command_timeout "
                  f"{timeout:g} s: the drives' own timeout would act first")
    c.require("path_tolerance", s.path_tolerance, s.path_tolerance <= TOLERANCE_MAX,
              f"must be at most {TOLERANCE_MAX:g} rad or m, else the path watchdog never fires")
    ranges = {jd.name: jd.upper - jd.lower for jd in cfg.joints}
    narrow = min(ranges, key=ranges.get)
    c.require("path_tolerance", s.path_tolerance, s.path_tolerance < ranges[narrow],
              f"must be below the smallest joint range ({narrow}: {ranges[narrow]:g}), else it cannot tell one end "
              f"of that joint's travel from the other")
    c.require("start_tolerance", s.start_tolerance, s.start_tolerance <= s.path_tolerance,
              f"must be at most path_tolerance {s.path_tolerance:g}: a start the path watchdog would stop at is no start")
    c.require("spin", s.spin, s.spin < period, f"must be shorter than the cycle ({period:g} s)")
    c.require("realtime_priority", s.realtime_priority, 0 <= s.realtime_priority <= 99,
              "SCHED_FIFO priorities are 1..99 (0: normal scheduling)")


def _check_joints(cfg: DrivesConfig) -> None:
    if not cfg.joints:
        raise ConfigError(f"{cfg.source}: no [[joints]]")
    names, ids = {}, {}
    for i, jd in enumerate(cfg.joints):
        c = RangeCheck(cfg.source, "joints", i, jd.name if isinstance(jd.name, str) else "")
        c.require("name", jd.name, isinstance(jd.name, str) and bool(jd.name.strip()), "a joint needs a name (a string)")
        c.require("node_id", jd.node_id, isinstance(jd.node_id, int) and not isinstance(jd.node_id, bool),
                  "must be an integer")
        c.require("name", jd.name, jd.name not in names, f"names the joint of [[joints]] #{names.get(jd.name, 0) + 1} again")
        c.require("node_id", jd.node_id, jd.node_id in CANOPEN_IDS, "a CANopen node id is 1..127")
        c.require("node_id", jd.node_id, jd.node_id not in ids, f"is the node id of {ids.get(jd.node_id)} too")
        names[jd.name], ids[jd.node_id] = i, jd.name
        c.require("direction", jd.direction, jd.direction in (1, -1), "must be 1 or -1")
        c.require("scale", jd.scale, jd.scale > 0, "must be > 0 motor units per joint unit (direction carries the sign)")
        c.require("lower", jd.lower, np.isfinite(jd.lower), "every joint needs its position limits lower and upper")
        c.require("upper", jd.upper, np.isfinite(jd.upper), "every joint needs its position limits lower and upper")
        c.require("upper", jd.upper, jd.lower < jd.upper, f"must be above lower = {jd.lower:g}")
        c.positive(jd, "velocity", "acceleration", "jerk", "following_error_window")
        window = min(TOLERANCE_MAX, WINDOW_RANGE_SHARE * (jd.upper - jd.lower))
        c.require("following_error_window", jd.following_error_window, jd.following_error_window <= window,
                  f"must be at most {window:g} (the lesser of {TOLERANCE_MAX:g} and {WINDOW_RANGE_SHARE:g} of the "
                  f"joint's range {jd.upper - jd.lower:g}), else the drive's following-error check never fires")


def _check_cia402(cfg: DrivesConfig) -> None:
    p, c = cfg.protocol, RangeCheck(cfg.source, "protocol")
    for key in ("heartbeat_period", "heartbeat_timeout", "following_error_time"):
        v = getattr(p, key)
        c.require(key, v, MS16[0] - 5e-4 < v < MS16[1] + 5e-4,
                  "CiA 402 drives take it in whole milliseconds, 1..65535 ms")
    for i, jd in enumerate(cfg.joints):
        j = RangeCheck(cfg.source, "joints", i, jd.name)
        for key in ("lower", "upper"):
            v = getattr(jd, key)
            j.require(key, v, abs(jd.to_motor(v)) < INT32, "beyond a drive's 32-bit position in counts (scale, offset)")


def _check_mit(cfg: DrivesConfig) -> None:
    p, r = cfg.protocol, cfg.protocol.mit
    c = RangeCheck(cfg.source, "protocol")
    for key in ("kp", "contact_kp"):
        c.require(key, getattr(p, key), getattr(p, key) <= r.kp_max, f"above the packing range's kp_max {r.kp_max:g}")
    for key in ("kd", "contact_kd", "stop_kd"):
        c.require(key, getattr(p, key), getattr(p, key) <= r.kd_max, f"above the packing range's kd_max {r.kd_max:g}")
    for i, jd in enumerate(cfg.joints):
        j = RangeCheck(cfg.source, "joints", i, jd.name)
        for key in ("lower", "upper"):
            v = getattr(jd, key)
            j.require(key, v, abs(float(jd.to_motor(v))) <= r.p_max,
                      f"is {float(jd.to_motor(v)):g} motor rad, beyond the packing range +-{r.p_max:g} ([protocol.mit] p_max)")
        j.require("velocity", jd.velocity, jd.velocity * jd.scale <= r.v_max,
                  f"is {jd.velocity * jd.scale:g} motor rad/s, beyond the packing range {r.v_max:g} ([protocol.mit] v_max)")


# family name -> its own checks (the family itself is found in drivers.protocol's registry);
# every registered family needs an entry: none is a MissingFamilyChecks, never a skipped check
FAMILY_CHECKS = {"cia402": _check_cia402, "mit": _check_mit}


class MissingFamilyChecks(LookupError):
    """A drive family registered in drivers.protocol without its checks in FAMILY_CHECKS: a
    mistake in the code, not in a config (so no ConfigError)."""


def family_checks(family: str):
    """The checks of a registered family; MissingFamilyChecks if FAMILY_CHECKS has none."""
    try:
        return FAMILY_CHECKS[family]
    except KeyError:
        raise MissingFamilyChecks(f"drive family {family!r} is registered (drivers.protocol.PROTOCOLS) but has no "
                                  f"checks in drivers.config.FAMILY_CHECKS: add them (even an empty function)") from None


def check_drives_config(cfg: DrivesConfig) -> DrivesConfig:
    """cfg, every value in its range; else ConfigValueError (ConfigError) naming table, key, value, why."""
    _check_joints(cfg)
    _check_bus(cfg)
    _check_protocol(cfg)
    _check_stream(cfg)
    return cfg


# A joint's scale in the config and the one its EDS's factor group gives agree when they differ by
# at most this share (the config's is written to ten digits: 166886.0536 for 2**20 / (2 pi)).
SCALE_AGREEMENT = 1e-6


def _eds_base(source: str) -> Path:
    """The directory relative eds paths are taken from: the config file's (else the working one)."""
    path = Path(source)
    return path.parent if path.is_file() else Path.cwd()


def _located(exc: EdsError, source: str, table: str, index: int | None, label: str) -> EdsError:
    """exc saying which key of which table named the file, with its file:line:col if found."""
    pos = None
    if Path(source).is_file():
        pos = value_position(read_text(source, "drives config"), table, "eds", index)
    section = f"[[{table}]] #{index + 1} ({label})" if index is not None else f"[{table}]"
    where = source + (f":{pos[0]}:{pos[1]}" if pos else "")
    return exc.named_by(f"{where} {section}")


def _joint_eds(jd: JointDrive, i: int, table: dict, proto: ProtocolConfig, source: str, others: dict[int, str]):
    """jd with its EDS file resolved, checked, and its scale from the file's factor group;
    others: COB-ID -> joint of the joints before (this one's are added)."""
    from drivers.cia402.eds import load_drive_eds, shared_cob_id  # drivers.cia402 imports drivers.errors, not this

    own = bool(jd.eds)
    key_table, index = ("joints", i) if own else ("protocol", None)
    path = _eds_base(source) / (jd.eds or proto.eds)
    check = RangeCheck(source, key_table, index, jd.name)
    check.require("eds", jd.eds or proto.eds, proto.family == "cia402",
                  f"an EDS describes a CANopen drive: family {proto.family!r} has none (CiA 402 only)")
    try:
        loaded = load_drive_eds(path, jd.node_id)
        shared = shared_cob_id(loaded, others)
        if shared is not None:
            raise shared
    except EdsError as exc:
        raise _located(exc, source, key_table, index, jd.name) from None
    others.update(dict.fromkeys(loaded.cob_ids, jd.name))
    per_rev = loaded.scaling.units_per_revolution()
    jd = replace(jd, eds=str(path))
    if per_rev is None:
        return jd
    RangeCheck(source, "joints", i, jd.name).positive(jd, "units_per_revolution")
    scale = per_rev / jd.units_per_revolution
    if "scale" not in table:
        return replace(jd, scale=scale)
    RangeCheck(source, "joints", i, jd.name).require(
        "scale", jd.scale, abs(jd.scale - scale) <= SCALE_AGREEMENT * scale,
        f"disagrees with {path}: {loaded.scaling.describe()} give {per_rev:.10g} position units per revolution, "
        f"{scale:.10g} per joint unit (units_per_revolution {jd.units_per_revolution:.10g}); give one of the two")
    return jd


def _with_eds(joints: list[JointDrive], tables: list[dict], proto: ProtocolConfig, source: str) -> list[JointDrive]:
    """The joints, each naming an EDS (its own or [protocol]'s) loaded and checked (_joint_eds),
    no two drives with the same PDO1 COB-IDs (a joint on the built-in dictionary has the
    predefined connection set's)."""
    if not proto.eds and not any(jd.eds for jd in joints):
        return joints
    from drivers.cia402.eds import builtin_cob_ids

    others = {cob: jd.name for jd in joints if not (jd.eds or proto.eds) and isinstance(jd.node_id, int)
              for cob in builtin_cob_ids(jd.node_id)}
    return [_joint_eds(jd, i, t, proto, source, others) if (jd.eds or proto.eds) else jd
            for i, (jd, t) in enumerate(zip(joints, tables))]


def drives_config_from_dict(data: dict, source: str = "<memory>") -> DrivesConfig:
    unknown = set(data) - {"bus", "protocol", "stream", "joints"}
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {', '.join(sorted(unknown))}")
    bus = typed_table(BusConfig, data.get("bus", {}), f"{source}: [bus]")
    proto = typed_table(ProtocolConfig, data.get("protocol", {}), f"{source}: [protocol]",
                        {"mit": lambda v, w: typed_table(MITRanges, v, w)})
    stream = typed_table(StreamConfig, data.get("stream", {}), f"{source}: [stream]")
    joints = []
    table = data.get("joints", [])
    if not isinstance(table, list):
        raise ConfigError(f"{source}: joints must be an array of tables ([[joints]])")
    for i, j in enumerate(table):
        where = f"{source}: [[joints]] #{i + 1}"
        if not isinstance(j, dict) or "name" not in j or "node_id" not in j:
            raise ConfigError(f"{where}: needs name and node_id")
        joints.append(typed_table(JointDrive, j, where))
    joints = _with_eds(joints, table, proto, source)
    return check_drives_config(DrivesConfig(source, bus, proto, stream, tuple(joints)))


def load_drives_config(path: str | Path) -> DrivesConfig:
    path = Path(path)
    return load_config(path, "drives config", lambda data: drives_config_from_dict(data, str(path)))


def default_drives_path(family: str = "cia402") -> Path:
    return Path(__file__).resolve().parent / "data" / f"panda_{family}.toml"
