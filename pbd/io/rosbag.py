"""A run as a ROS 2 bag (MCAP storage): the trajectory, the plan's paths and the execution log,
for ``ros2 bag play``, Foxglove, PlotJuggler and ros2_control's tools, with no ROS installation.

Method: the files are read with the project's readers (pbd-trajectory/1, pbd-plan/1; an
execution log directory of ``pbd execute --log``: ``joints.csv`` and ``summary.json``, see
drivers/execute.py), turned into ROS 2 messages, serialised as CDR and written by ``rosbags``
(rosbag2 format version 9, MCAP storage; message definitions of ROS 2 Humble's typestore,
whose fields and RIHS01 type hashes are Jazzy's too for these messages: Jazzy's Marker only adds
the constant ARROW_STRIP). An output named ``*.mcap`` is one MCAP file (it holds the
rosbag2 metadata record too); any other name is a rosbag2 directory (``metadata.yaml`` and
``NAME.mcap``). Format version 9 is what Jazzy writes; rosbag2 reads older versions, not newer
ones, so on Humble a directory bag is opened after ``ros2 bag reindex`` (without its
metadata.yaml). The bag is written in a hidden temporary directory beside the output and moved
into place when complete; an existing output is never replaced.

Topics (frame ids are REP 105-style names; ``task`` is the task frame of the spec). Those with
one message are offered as /tf_static is (reliable, transient local, depth 1: a subscriber that
joins a replay late still gets them); the others with the player's default QoS.

- ``/tf_static`` (tf2_msgs/msg/TFMessage, once, transient local): ``world`` -> ``task`` from the
  trajectory's ``task_frame`` (T_world_task). ``world`` is the robot model's world frame (the
  URDF's root link at its origin), as in robot/placement.py.
- ``/pbd/trajectory`` (trajectory_msgs/msg/JointTrajectory, once): every sample, positions and
  velocities, ``time_from_start`` = t.
- ``/pbd/trajectory/meta`` (std_msgs/msg/String, once): the trajectory's sidecar as JSON (robot,
  limits, task frame, grasp, gripper and the retargeting report).
- ``/pbd/joint_states/commanded`` (sensor_msgs/msg/JointState): one message per trajectory
  sample, at the control rate.
- with a plan: ``/pbd/plan/command`` (nav_msgs/msg/Path in ``task``, once): the C-space command
  as body poses in the task frame (formats.md's kinematic contract: position (0, y, z), a
  rotation of theta about the task x axis; delta is no pose and is left out);
  ``/pbd/plan/demonstrated`` and ``/pbd/plan/derived`` (visualization_msgs/msg/MarkerArray in
  ``task``, once): one LINE_STRIP per plan segment (namespace the demonstration, id the segment's
  index, text its state), points (0, y, z); ``/pbd/plan`` (std_msgs/msg/String, once): the sequence and each
  segment's state, demo, index and method as JSON, marker by marker.
- with a log: ``/pbd/joint_states/measured`` (sensor_msgs/msg/JointState, one per cycle; a
  position the drives did not report is NaN); ``/pbd/execution/summary`` (std_msgs/msg/String:
  summary.json as JSON) and ``/diagnostics`` (diagnostic_msgs/msg/DiagnosticArray: one status
  "pbd execute", OK when the run completed, ERROR otherwise, its message the stop reason, the
  scalar figures as key-values), both at the last cycle.

Time: log time and header stamps are ``start_ns`` (default 0, the Unix epoch, so the same
inputs give the same bag bytes) plus t [s] in integer nanoseconds (rounded). Trajectory samples
are at their t; the measured joint states at joints.csv's t less its first row's, i.e. the first
streaming cycle, which sends the trajectory's first sample, is t = 0 (on both of the log's
clocks; with ``--approach`` the approach's cycles come first, so the run's trajectory starts
later by their duration). Messages without time of their own (tf_static, plan, meta) are at
``start_ns``.

Units: m, rad, s (REP 103: SI units, right-handed frames, quaternions (x, y, z, w)); joint
positions in rad (revolute) or m (prismatic, the gripper finger), velocities per s. Joint names
are the trajectory's, in its order.

Sources: REP 103 (units and conventions), REP 105 (coordinate frames), the ROS 2 message
definitions (common_interfaces: sensor_msgs, trajectory_msgs, nav_msgs, visualization_msgs,
diagnostic_msgs, std_msgs; geometry2: tf2_msgs), the MCAP specification (mcap.dev) and the
rosbags documentation (ternaris.gitlab.io/rosbags); ../shared/spec/formats.md for the inputs.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pbd.errors import FileFormatError, InputError, TrajectoryFormatError

log = logging.getLogger(__name__)

WORLD_FRAME = "world"
TASK_FRAME = "task"

TOPICS = {
    "tf_static": ("/tf_static", "tf2_msgs/msg/TFMessage"),
    "trajectory": ("/pbd/trajectory", "trajectory_msgs/msg/JointTrajectory"),
    "meta": ("/pbd/trajectory/meta", "std_msgs/msg/String"),
    "commanded": ("/pbd/joint_states/commanded", "sensor_msgs/msg/JointState"),
    "command": ("/pbd/plan/command", "nav_msgs/msg/Path"),
    "demonstrated": ("/pbd/plan/demonstrated", "visualization_msgs/msg/MarkerArray"),
    "derived": ("/pbd/plan/derived", "visualization_msgs/msg/MarkerArray"),
    "plan": ("/pbd/plan", "std_msgs/msg/String"),
    "measured": ("/pbd/joint_states/measured", "sensor_msgs/msg/JointState"),
    "summary": ("/pbd/execution/summary", "std_msgs/msg/String"),
    "diagnostics": ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
}

# marker colours (r, g, b, a) and line width [m]
_COLOURS = {"demonstrated": (0.6, 0.6, 0.6, 1.0), "derived": (0.1, 0.5, 1.0, 1.0)}
_LINE_WIDTH = 0.0005


class BagError(InputError):
    """The bag cannot be written as asked (e.g. the output exists already): exit code 2."""


@dataclass
class BagSummary:
    """What was written: path; topics: topic -> (message type, message count); duration [s]
    from the first to the last message."""

    path: Path
    topics: dict = field(default_factory=dict)
    duration: float = 0.0

    def lines(self) -> list[str]:
        """What ``pbd export`` prints: the bag, then one line per topic (type, messages)."""
        total = sum(n for _, n in self.topics.values())
        width = max((len(t) for t in self.topics), default=0)
        return [f"wrote {self.path}: {len(self.topics)} topics, {total} messages over {self.duration:.3f} s",
                *(f"  {t:{width}s}  {kind}  {n}" for t, (kind, n) in self.topics.items())]


@dataclass
class ExecutionLog:
    """An execution log directory: t (n,) [s] from its first cycle; measured (n, joints) [rad
    or m], NaN where not reported; summary: summary.json's content."""

    t: np.ndarray
    measured: np.ndarray
    summary: dict


# --- reading -----------------------------------------------------------------------------------

def read_execution_log(log_dir: str | Path, joints: list[str]) -> ExecutionLog:
    """joints.csv and summary.json of ``pbd execute --log log_dir`` for the trajectory's joints
    (same names, same order). A missing or bad file raises a FileFormatError (exit code 2)
    naming the file, the line and why."""
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise BagError(f"{log_dir}: no such execution log directory")
    summary = _read_summary(log_dir / "summary.json")
    t, measured = _read_joints_csv(log_dir / "joints.csv", joints)
    return ExecutionLog(t - t[0], measured, summary)


def _read_summary(path: Path) -> dict:
    """summary.json as written by drivers.execute (Python's json: a figure not measured can be
    NaN there, so this is not the strict pbd.io.jsonio reader)."""
    try:
        data = json.loads(path.read_bytes().decode("utf-8-sig"))
    except FileNotFoundError:
        raise FileFormatError(path, "execution summary not found (no such file)") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"not JSON: {exc.msg} (column {exc.colno})", exc.lineno) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(path, f"cannot read the execution summary ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("stop_reason"), str):
        raise FileFormatError(path, "not an execution summary (no 'stop_reason' text)")
    return data


def _read_joints_csv(path: Path, joints: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """t (n,) [s] and the measured positions (n, joints) of an execution's joints.csv."""
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise FileFormatError(path, "execution log joints.csv not found (no such file)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(path, f"cannot read the execution log ({exc})") from None
    rows = list(csv.reader(io.StringIO(text)))
    expected = ["t", *(f"{j}.cmd" for j in joints), *(f"{j}.meas" for j in joints), "lateness_us"]
    if not rows or [h.strip() for h in rows[0]] != expected:
        found = rows[0] if rows else []
        raise FileFormatError(path, f"header must be {','.join(expected)} (the trajectory's joints), "
                                    f"got {','.join(found)[:120]!r}", 1)
    columns = ["t", *(f"{j}.meas" for j in joints)]
    index = [expected.index(c) for c in columns]
    values = [_numbers(path, n, row, columns, index, len(expected)) for n, row in enumerate(rows[1:], start=2)]
    if not values:
        raise FileFormatError(path, "no cycles", 2)
    data = np.array(values)
    back = np.flatnonzero(np.diff(data[:, 0]) <= 0)
    if len(back):
        raise FileFormatError(path, "t must increase from line to line", int(back[0]) + 3, "t")
    return data[:, 0], data[:, 1:]


def _numbers(path: Path, line: int, row: list[str], columns: list[str], index: list[int], width: int) -> list[float]:
    """The row's values of columns (at index); t must be finite, a measurement may be nan."""
    if len(row) != width:
        raise FileFormatError(path, f"{len(row)} fields, expected {width}", line)
    out = []
    for col, i in zip(columns, index):
        try:
            value = float(row[i])
        except ValueError:
            raise FileFormatError(path, f"not a number: {row[i].strip()!r}", line, col) from None
        if math.isinf(value) or (col == "t" and math.isnan(value)):
            raise FileFormatError(path, f"non-finite value {row[i].strip()!r}", line, col)
        out.append(value)
    return out


def _read_plan(path: str | Path) -> dict:
    """A pbd-plan/1 file (pbd.plan.planner.read_plan) with each segment's paths checked."""
    from pbd.errors import PlanFormatError
    from pbd.plan.planner import read_plan

    plan = read_plan(path)
    segments = plan.get("segments", [])
    if not isinstance(segments, list):
        raise PlanFormatError(path, "'segments' must be a list")
    for i, seg in enumerate(segments):
        for key in ("demonstrated", "derived"):
            if not _cspace_points(seg.get(key) if isinstance(seg, dict) else None):
                raise PlanFormatError(path, f"segments[{i}].{key} must be a list of [y, z, theta, delta]")
    return plan


def _cspace_points(pts) -> bool:
    """Whether pts is a list of [y, z, theta, delta] lists of finite numbers."""
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)  # noqa: E731
    return isinstance(pts, list) and all(isinstance(p, list) and len(p) == 4 and all(map(number, p)) for p in pts)


def _strict(data):
    """data with every non-finite float as None (null), so that its JSON text is JSON."""
    if isinstance(data, dict):
        return {k: _strict(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_strict(v) for v in data]
    if isinstance(data, float) and not math.isfinite(data):
        return None
    return data


# --- messages ----------------------------------------------------------------------------------

def nanoseconds(t: np.ndarray, start_ns: int = 0) -> np.ndarray:
    """Times t [s] as integer nanoseconds from start_ns [ns] (rounded to the nearest)."""
    return start_ns + np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64)


class _Messages:
    """Builders of the bag's messages from one typestore (rosbags' ROS 2 Humble types)."""

    def __init__(self):
        from rosbags.typesys import Stores, get_typestore

        self.store = get_typestore(Stores.ROS2_HUMBLE)
        self.T = self.store.types

    def time(self, ns: int):
        return self.T["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))

    def duration(self, ns: int):
        return self.T["builtin_interfaces/msg/Duration"](sec=int(ns // 1_000_000_000),
                                                         nanosec=int(ns % 1_000_000_000))

    def header(self, ns: int, frame: str = ""):
        return self.T["std_msgs/msg/Header"](stamp=self.time(ns), frame_id=frame)

    def string(self, data) -> object:
        """data as strict JSON text (keys sorted; NaN and infinities as null)."""
        return self.T["std_msgs/msg/String"](data=json.dumps(_strict(data), sort_keys=True, allow_nan=False))

    def tf_static(self, task_frame: np.ndarray, ns: int):
        """world -> task from T_world_task (4, 4) [m]."""
        from scipy.spatial.transform import Rotation

        x, y, z, w = Rotation.from_matrix(task_frame[:3, :3]).as_quat()
        tx, ty, tz = (float(v) for v in task_frame[:3, 3])
        transform = self.T["geometry_msgs/msg/Transform"](
            translation=self.T["geometry_msgs/msg/Vector3"](x=tx, y=ty, z=tz),
            rotation=self.T["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w)))
        stamped = self.T["geometry_msgs/msg/TransformStamped"](header=self.header(ns, WORLD_FRAME),
                                                               child_frame_id=TASK_FRAME, transform=transform)
        return self.T["tf2_msgs/msg/TFMessage"](transforms=[stamped])

    def joint_trajectory(self, joints: list[str], t_ns: np.ndarray, positions: np.ndarray, velocities: np.ndarray,
                         ns: int):
        """The whole trajectory: t_ns (n,) [ns] from ns, positions, velocities (n, joints)."""
        empty = np.zeros(0)
        point = self.T["trajectory_msgs/msg/JointTrajectoryPoint"]
        points = [point(positions=p, velocities=v, accelerations=empty, effort=empty,
                        time_from_start=self.duration(int(k - ns)))
                  for k, p, v in zip(t_ns, positions, velocities)]
        return self.T["trajectory_msgs/msg/JointTrajectory"](header=self.header(ns), joint_names=list(joints),
                                                             points=points)

    def joint_state(self, joints: list[str], ns: int, position: np.ndarray, velocity: np.ndarray | None = None):
        empty = np.zeros(0)
        return self.T["sensor_msgs/msg/JointState"](header=self.header(int(ns)), name=list(joints),
                                                    position=np.ascontiguousarray(position, dtype=float),
                                                    velocity=empty if velocity is None else
                                                    np.ascontiguousarray(velocity, dtype=float), effort=empty)

    def body_path(self, q: np.ndarray, ns: int):
        """C-space points q (n, 4) as body poses in the task frame: position (0, y, z) [m],
        orientation theta [rad] about the task x axis."""
        P = self.T
        half = 0.5 * q[:, 2]
        poses = [P["geometry_msgs/msg/PoseStamped"](
            header=self.header(ns, TASK_FRAME),
            pose=P["geometry_msgs/msg/Pose"](position=P["geometry_msgs/msg/Point"](x=0.0, y=float(y), z=float(z)),
                                             orientation=P["geometry_msgs/msg/Quaternion"](
                                                 x=float(np.sin(h)), y=0.0, z=0.0, w=float(np.cos(h)))))
            for y, z, h in zip(q[:, 0], q[:, 1], half)]
        return P["nav_msgs/msg/Path"](header=self.header(ns, TASK_FRAME), poses=poses)

    def segment_markers(self, segments: list[dict], key: str, ns: int):
        """One LINE_STRIP per segment's `key` path ("demonstrated" or "derived"), points
        (0, y, z) [m] in the task frame; namespace the demo, id the segment's index, text its
        state."""
        return self.T["visualization_msgs/msg/MarkerArray"](markers=[self.line_strip(
            np.asarray(seg[key], dtype=float).reshape(-1, 4), str(seg.get("demo", "")), int(seg.get("index", 0)),
            str(seg.get("state", "")), _COLOURS[key], ns) for seg in segments])

    def line_strip(self, q: np.ndarray, namespace: str, ident: int, text: str, rgba: tuple, ns: int):
        """A LINE_STRIP marker through C-space points q (n, 4) at (0, y, z) [m] in the task frame."""
        P = self.T
        point, nothing = P["geometry_msgs/msg/Point"], np.zeros(0, np.uint8)
        r, g, b, a = rgba
        return P["visualization_msgs/msg/Marker"](
            header=self.header(ns, TASK_FRAME), ns=namespace, id=ident, type=4, action=0,  # LINE_STRIP, ADD
            pose=P["geometry_msgs/msg/Pose"](position=point(x=0.0, y=0.0, z=0.0),
                                             orientation=P["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
            scale=P["geometry_msgs/msg/Vector3"](x=_LINE_WIDTH, y=0.0, z=0.0),
            color=P["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a), lifetime=self.duration(0), frame_locked=False,
            points=[point(x=0.0, y=float(y), z=float(z)) for y, z in q[:, :2]], colors=[], texture_resource="",
            texture=P["sensor_msgs/msg/CompressedImage"](header=self.header(ns), format="", data=nothing),
            uv_coordinates=[], text=text, mesh_resource="",
            mesh_file=P["visualization_msgs/msg/MeshFile"](filename="", data=nothing), mesh_use_embedded_materials=False)

    def diagnostics(self, summary: dict, ns: int):
        """summary.json as one DiagnosticStatus: OK if the run completed, else ERROR."""
        P = self.T
        status = P["diagnostic_msgs/msg/DiagnosticStatus"]
        stop = summary.get("stop")
        completed = (stop.get("reason") if isinstance(stop, dict) else summary.get("stop_reason")) == "completed"
        values = [P["diagnostic_msgs/msg/KeyValue"](key=k, value=v) for k, v in _flat(summary)]
        item = status(level=status.OK if completed else status.ERROR, name="pbd execute",
                      message=str(summary.get("stop_reason", "")), hardware_id="", values=values)
        return P["diagnostic_msgs/msg/DiagnosticArray"](header=self.header(ns), status=[item])


def _flat(data, prefix: str = "") -> list[tuple[str, str]]:
    """A summary's scalars as (dotted key, text) pairs; lists of numbers become one JSON text."""
    out = []
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _flat(v, key + ".")
        else:
            out.append((key, v if isinstance(v, str) else json.dumps(_strict(v))))
    return out


# --- writing -----------------------------------------------------------------------------------

def _latched_qos():
    """rosbags' Qos for the once-only topics: reliable, transient local, depth 1 (as /tf_static)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL, deadline=never, lifespan=never,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=never,
               avoid_ros_namespace_conventions=False)


def _messages(traj, plan: dict | None, run: ExecutionLog | None, start_ns: int, build: _Messages):
    """(key, log time [ns], message) for every message of the bag, in the order written."""
    t_ns = nanoseconds(traj.t, start_ns)
    meta = {"format": "pbd-trajectory/1", "rate_hz": traj.rate_hz, "joints": traj.joints, **traj.meta}
    yield "tf_static", start_ns, build.tf_static(np.asarray(traj.meta["task_frame"], dtype=float), start_ns)
    yield "meta", start_ns, build.string(meta)
    yield "trajectory", start_ns, build.joint_trajectory(traj.joints, t_ns, traj.positions, traj.velocities, start_ns)
    if plan is not None:
        segments = plan.get("segments", [])
        yield "plan", start_ns, build.string({
            "sequence": plan.get("sequence", []),
            "segments": [{k: s.get(k) for k in ("state", "demo", "index", "method")} for s in segments]})
        yield "command", start_ns, build.body_path(np.asarray(plan["command"], dtype=float), start_ns)
        for key in ("demonstrated", "derived"):
            yield key, start_ns, build.segment_markers(segments, key, start_ns)
    for k, p, v in zip(t_ns, traj.positions, traj.velocities):
        yield "commanded", int(k), build.joint_state(traj.joints, int(k), p, v)
    if run is not None:
        m_ns = nanoseconds(run.t, start_ns)
        for k, p in zip(m_ns, run.measured):
            yield "measured", int(k), build.joint_state(traj.joints, int(k), p)
        end = int(m_ns[-1])
        yield "summary", end, build.string(run.summary)
        yield "diagnostics", end, build.diagnostics(run.summary, end)


def _task_frame(traj) -> None:
    """The trajectory's task_frame must be a 4 x 4 rigid transform (formats.md)."""
    tf = traj.meta.get("task_frame")
    try:
        T = np.asarray(tf, dtype=float)
    except (TypeError, ValueError):
        T = np.zeros(0)
    rigid = T.shape == (4, 4) and np.all(np.isfinite(T)) and np.allclose(T[3], [0, 0, 0, 1]) and \
        np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) and np.linalg.det(T[:3, :3]) > 0
    if not rigid:
        from pbd.io.trajectory import stem_paths

        raise TrajectoryFormatError(stem_paths(traj.source)[1], "'task_frame' must be a 4 x 4 rigid transform "
                                                                "(row-major, last row 0 0 0 1)")


def write_bag(trajectory_path: str | Path, bag_path: str | Path, plan_path: str | Path | None = None,
              log_dir: str | Path | None = None, start_ns: int = 0) -> BagSummary:
    """Write the trajectory (pbd-trajectory/1), optionally its plan (pbd-plan/1) and an
    execution log directory, as a ROS 2 bag at bag_path (``*.mcap``: one MCAP file; otherwise a
    rosbag2 directory). start_ns [ns]: the bag time of the trajectory's t = 0. Returns what was
    written. Bad input (a missing or malformed file, an existing output) raises an InputError
    (exit code 2) and leaves no output."""
    from pbd.io.trajectory import read_trajectory

    bag_path = Path(bag_path)
    if bag_path.exists() or bag_path.is_symlink():
        raise BagError(f"{bag_path}: exists already; a bag is never overwritten")
    traj = read_trajectory(trajectory_path)
    _task_frame(traj)
    plan = _read_plan(plan_path) if plan_path is not None else None
    run = read_execution_log(log_dir, traj.joints) if log_dir is not None else None
    build = _Messages()
    summary = _write(bag_path, _messages(traj, plan, run, int(start_ns), build), build.store)
    log.info("wrote %s: %s", bag_path, ", ".join(f"{t} {n}" for t, (_, n) in summary.topics.items()))
    return summary


def _write(bag_path: Path, messages, store) -> BagSummary:
    """Write (key, ns, message) items into a bag at bag_path with the typestore store, through a
    temporary directory beside it."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    parent = bag_path.parent
    parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{bag_path.name}.", suffix=".partial", dir=parent))
    stem = bag_path.stem if bag_path.suffix.lower() == ".mcap" else bag_path.name
    inner = scratch / stem
    connections, counts, first, last = {}, {}, None, None
    try:
        writer = Writer(inner, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        try:
            for key, ns, msg in messages:
                topic, msgtype = TOPICS[key]
                if key not in connections:
                    qos = [_latched_qos()] if key not in ("commanded", "measured", "summary", "diagnostics") else []
                    connections[key] = writer.add_connection(topic, msgtype, typestore=store,
                                                             offered_qos_profiles=qos)
                writer.write(connections[key], ns, store.serialize_cdr(msg, msgtype))
                counts[key] = counts.get(key, 0) + 1
                first = ns if first is None else min(first, ns)
                last = ns if last is None else max(last, ns)
        finally:
            writer.close()
        _place(inner, bag_path)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    topics = {TOPICS[k][0]: (TOPICS[k][1], n) for k, n in counts.items()}
    return BagSummary(bag_path, topics, ((last or 0) - (first or 0)) / 1e9)


def _place(inner: Path, bag_path: Path) -> None:
    """Move the finished bag directory (or, for ``*.mcap``, its MCAP file) to bag_path, never
    replacing anything there."""
    try:
        if bag_path.suffix.lower() == ".mcap":
            os.link(inner / f"{inner.name}.mcap", bag_path)  # fails if the name is taken
        else:
            if bag_path.exists():
                raise FileExistsError(bag_path)
            inner.rename(bag_path)
    except FileExistsError:
        raise BagError(f"{bag_path}: exists already; a bag is never overwritten") from None
