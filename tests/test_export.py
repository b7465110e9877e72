"""pbd.io.rosbag: a run as a ROS 2 bag (MCAP), read back with another library than the writer's.

The bag is written by rosbags and read here by ``mcap`` with ``mcap_ros2``'s decoder (its own
CDR parser, from the schemas in the file), then compared with the sources: the trajectory CSV
(parsed here with numpy, not with the product's reader), the plan JSON, the execution log's
joints.csv and summary.json. Units: m, rad, s; stamps in ns.
"""

from __future__ import annotations

import json
import shutil
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from pbd.errors import FileFormatError, InputError, TrajectoryFormatError
from pbd.io.rosbag import write_bag

FLOAT = 1e-12  # [rad, m]: values go through the bag as float64, so they come back unchanged


@pytest.fixture(scope="module")
def execution_log(default_trajectory_file, tmp_path_factory) -> Path:
    """The default trajectory executed on virtual drives in lockstep: bus.log, joints.csv, summary.json."""
    from pbd import pipeline

    out = tmp_path_factory.mktemp("export_log") / "execute"
    pipeline.execute(default_trajectory_file, log=out)
    return out


@pytest.fixture(scope="module")
def bag(default_trajectory_file, default_plan_file, execution_log, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export_bag") / "run.mcap"
    write_bag(default_trajectory_file, out, plan_path=default_plan_file, log_dir=execution_log)
    return out


def read_bag(path: Path) -> dict:
    """topic -> list of (schema name, log time [ns], decoded message), in log-time order."""
    out = defaultdict(list)
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out[channel.topic].append((schema.name, message.log_time, decoded))
    return dict(out)


@pytest.fixture(scope="module")
def topics(bag) -> dict:
    return read_bag(bag)


@pytest.fixture(scope="module")
def trajectory_csv(default_trajectory_file):
    """(joint names, t (n,) [s], positions, velocities (n, joints)) straight from the CSV."""
    header = default_trajectory_file.read_text().split("\n", 1)[0].split(",")
    data = np.loadtxt(default_trajectory_file, delimiter=",", skiprows=1, ndmin=2)
    n = (len(header) - 1) // 2
    return header[1:1 + n], data[:, 0], data[:, 1:1 + n], data[:, 1 + n:]


def stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def test_the_bag_holds_the_runs_topics_with_their_ros_message_types(topics):
    types = {topic: {m[0] for m in msgs} for topic, msgs in topics.items()}
    assert types == {
        "/tf_static": {"tf2_msgs/msg/TFMessage"},
        "/pbd/trajectory": {"trajectory_msgs/msg/JointTrajectory"},
        "/pbd/trajectory/meta": {"std_msgs/msg/String"},
        "/pbd/joint_states/commanded": {"sensor_msgs/msg/JointState"},
        "/pbd/joint_states/measured": {"sensor_msgs/msg/JointState"},
        "/pbd/plan": {"std_msgs/msg/String"},
        "/pbd/plan/command": {"nav_msgs/msg/Path"},
        "/pbd/plan/demonstrated": {"visualization_msgs/msg/MarkerArray"},
        "/pbd/plan/derived": {"visualization_msgs/msg/MarkerArray"},
        "/pbd/execution/summary": {"std_msgs/msg/String"},
        "/diagnostics": {"diagnostic_msgs/msg/DiagnosticArray"},
    }
    once = set(types) - {"/pbd/joint_states/commanded", "/pbd/joint_states/measured"}
    assert all(len(topics[t]) == 1 for t in once)


def test_one_commanded_joint_state_per_sample_equals_the_trajectory_csv(topics, trajectory_csv):
    names, t, positions, velocities = trajectory_csv
    states = topics["/pbd/joint_states/commanded"]
    assert len(states) == len(t)
    assert all(list(m[2].name) == names for m in states)
    got_p = np.array([m[2].position for m in states])
    got_v = np.array([m[2].velocity for m in states])
    assert np.max(np.abs(got_p - positions)) <= FLOAT
    assert np.max(np.abs(got_v - velocities)) <= FLOAT
    log_ns = np.array([m[1] for m in states])
    header_ns = np.array([stamp(m[2].header) for m in states])
    assert np.max(np.abs(log_ns - t * 1e9)) <= 1.0
    assert np.array_equal(header_ns, log_ns)


def test_the_joint_trajectory_message_holds_every_sample_at_its_time_from_start(topics, trajectory_csv):
    names, t, positions, velocities = trajectory_csv
    (_, log_ns, msg), = topics["/pbd/trajectory"]
    assert log_ns == 0 and list(msg.joint_names) == names and len(msg.points) == len(t)
    from_start = np.array([p.time_from_start.sec * 1e9 + p.time_from_start.nanosec for p in msg.points])
    assert np.max(np.abs(from_start - t * 1e9)) <= 1.0
    assert np.max(np.abs(np.array([p.positions for p in msg.points]) - positions)) <= FLOAT
    assert np.max(np.abs(np.array([p.velocities for p in msg.points]) - velocities)) <= FLOAT


def test_measured_joint_states_are_the_logs_measurements_from_its_first_cycle(topics, execution_log, trajectory_csv):
    names = trajectory_csv[0]
    header = (execution_log / "joints.csv").read_text().split("\n", 1)[0].split(",")
    data = np.genfromtxt(execution_log / "joints.csv", delimiter=",", skip_header=1)
    meas = data[:, [header.index(f"{j}.meas") for j in names]]
    states = topics["/pbd/joint_states/measured"]
    assert len(states) == len(data) > 0
    assert all(list(m[2].name) == names and len(m[2].velocity) == 0 for m in states)
    got = np.array([m[2].position for m in states])
    assert np.array_equal(np.isnan(got), np.isnan(meas))
    assert np.nanmax(np.abs(got - meas)) <= FLOAT
    t = data[:, 0] - data[0, 0]
    assert np.max(np.abs(np.array([m[1] for m in states]) - t * 1e9)) <= 1.0


def test_the_frame_tree_puts_the_task_frame_where_the_trajectory_says(topics, default_trajectory_file):
    meta = json.loads(default_trajectory_file.with_suffix(".json").read_text())
    task_frame = np.array(meta["task_frame"])
    (_, _, tf), = topics["/tf_static"]
    (x,) = tf.transforms
    assert (x.header.frame_id, x.child_frame_id) == ("world", "task")
    r = x.transform.rotation
    assert np.max(np.abs(Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix() - task_frame[:3, :3])) <= 1e-12
    p = x.transform.translation
    assert np.max(np.abs(np.array([p.x, p.y, p.z]) - task_frame[:3, 3])) <= FLOAT
    frames = {"world", "task"}
    (_, _, path), = topics["/pbd/plan/command"]
    assert path.header.frame_id in frames and {ps.header.frame_id for ps in path.poses} <= frames
    for key in ("/pbd/plan/demonstrated", "/pbd/plan/derived"):
        assert {m.header.frame_id for m in topics[key][0][2].markers} <= frames


def test_the_command_path_is_the_plans_command_as_body_poses_in_the_task_plane(topics, default_plan_file):
    command = np.array(json.loads(default_plan_file.read_text())["command"])
    (_, _, path), = topics["/pbd/plan/command"]
    assert len(path.poses) == len(command)
    pos = np.array([[ps.pose.position.x, ps.pose.position.y, ps.pose.position.z] for ps in path.poses])
    assert np.max(np.abs(pos - np.column_stack([np.zeros(len(command)), command[:, :2]]))) <= FLOAT
    quat = np.array([[ps.pose.orientation.x, ps.pose.orientation.y, ps.pose.orientation.z, ps.pose.orientation.w]
                     for ps in path.poses])
    rotvec = Rotation.from_quat(quat).as_rotvec()
    assert np.max(np.abs(rotvec[:, 1:])) <= 1e-12  # about the task x axis only
    assert np.max(np.abs(rotvec[:, 0] - command[:, 2])) <= 1e-9  # |theta| < pi on this task


def test_each_plan_segment_is_one_marker_with_its_paths_points(topics, default_plan_file):
    plan = json.loads(default_plan_file.read_text())
    (_, _, listing), = topics["/pbd/plan"]
    listed = json.loads(listing.data)
    assert listed["sequence"] == plan["sequence"]
    for key in ("demonstrated", "derived"):
        markers = topics[f"/pbd/plan/{key}"][0][2].markers
        assert len(markers) == len(plan["segments"]) == len(listed["segments"])
        assert len({(m.ns, m.id) for m in markers}) == len(markers)
        for m, seg, item in zip(markers, plan["segments"], listed["segments"]):
            assert (m.ns, m.id, m.type, m.text) == (seg["demo"], seg["index"], 4, seg["state"])
            assert (item["demo"], item["index"], item["state"]) == (seg["demo"], seg["index"], seg["state"])
            pts = np.array([[p.x, p.y, p.z] for p in m.points])
            q = np.array(seg[key])
            assert np.max(np.abs(pts - np.column_stack([np.zeros(len(q)), q[:, :2]]))) <= FLOAT


def test_the_stop_reason_and_figures_come_as_json_and_as_diagnostics(topics, execution_log, default_trajectory_file):
    summary = json.loads((execution_log / "summary.json").read_text())
    (_, end_ns, text), = topics["/pbd/execution/summary"]
    assert json.loads(text.data) == summary
    last = topics["/pbd/joint_states/measured"][-1][1]
    assert end_ns == last
    (_, _, diag), = topics["/diagnostics"]
    (status,) = diag.status
    values = {v.key: v.value for v in status.values}
    assert status.level == 0 and status.message == summary["stop_reason"] == "completed"
    assert values["stop_reason"] == "completed" and int(values["cycles"]) == summary["cycles"] > 0
    meta = json.loads(topics["/pbd/trajectory/meta"][0][2].data)
    sidecar = json.loads(default_trajectory_file.with_suffix(".json").read_text())
    assert meta["joints"] == sidecar["joints"] and meta["report"] == sidecar["report"]
    assert 0 < meta["report"]["ik_position_error"] <= 1e-4  # [m]: the retargeting's acceptance


def test_the_same_inputs_give_the_same_bag_bytes(default_trajectory_file, default_plan_file, tmp_path):
    paths = [tmp_path / d / "run.mcap" for d in ("a", "b")]
    for p in paths:
        write_bag(default_trajectory_file, p, plan_path=default_plan_file)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["run.mcap"]  # no scratch left


def test_a_name_without_mcap_gives_a_rosbag2_directory(default_trajectory_file, trajectory_csv, tmp_path):
    from ruamel.yaml import YAML

    out = write_bag(default_trajectory_file, tmp_path / "run", start_ns=1_700_000_000_000_000_000).path
    assert sorted(p.name for p in out.iterdir()) == ["metadata.yaml", "run.mcap"]
    info = YAML(typ="safe").load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["storage_identifier"] == "mcap"
    counts = {x["topic_metadata"]["name"]: x["message_count"] for x in info["topics_with_message_count"]}
    assert counts["/pbd/joint_states/commanded"] == len(trajectory_csv[1])
    states = read_bag(out / "run.mcap")["/pbd/joint_states/commanded"]
    assert states[0][1] == 1_700_000_000_000_000_000
    assert abs(states[-1][1] - 1_700_000_000_000_000_000 - trajectory_csv[1][-1] * 1e9) <= 1.0


# --- bad input: one line, exit code 2, nothing written ------------------------------------------

def copy_trajectory(src: Path, dst_dir: Path, edit=None) -> Path:
    dst = dst_dir / "traj.csv"
    shutil.copy(src, dst)
    meta = json.loads(src.with_suffix(".json").read_text())
    if edit:
        edit(meta)
    dst.with_suffix(".json").write_text(json.dumps(meta))
    return dst


def refused(tmp_path, error, *args, **kwargs) -> str:
    out = tmp_path / "out.mcap"
    with pytest.raises(error) as caught:
        write_bag(*args, out, **kwargs)
    assert isinstance(caught.value, InputError) and caught.value.exit_code == 2
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out.mcap")]
    text = str(caught.value)
    assert "\n" not in text
    return text


def test_a_missing_trajectory_is_refused_in_one_line(tmp_path):
    assert "not found" in refused(tmp_path, TrajectoryFormatError, tmp_path / "none.csv")


def test_a_trajectory_the_reader_refuses_is_refused(default_trajectory_file, tmp_path):
    traj = copy_trajectory(default_trajectory_file, tmp_path, lambda m: m.update(format="pbd-trajectory/0"))
    assert "format" in refused(tmp_path, TrajectoryFormatError, traj)


def test_a_task_frame_that_is_no_rigid_transform_is_refused(default_trajectory_file, tmp_path):
    traj = copy_trajectory(default_trajectory_file, tmp_path, lambda m: m["task_frame"][0].__setitem__(0, 2.0))
    assert "task_frame" in refused(tmp_path, TrajectoryFormatError, traj)


def test_an_existing_output_is_never_replaced(default_trajectory_file, tmp_path):
    out = tmp_path / "out.mcap"
    out.write_bytes(b"keep")
    with pytest.raises(InputError, match="exists already"):
        write_bag(default_trajectory_file, out)
    assert out.read_bytes() == b"keep"


def test_a_missing_log_directory_is_refused(default_trajectory_file, tmp_path):
    assert "no such execution log" in refused(tmp_path, InputError, default_trajectory_file,
                                              log_dir=tmp_path / "nolog")


def test_a_log_of_other_joints_is_refused_naming_the_header(default_trajectory_file, execution_log, tmp_path):
    log_dir = tmp_path / "log"
    shutil.copytree(execution_log, log_dir)
    csv = log_dir / "joints.csv"
    csv.write_text(csv.read_text().replace("panda_joint1.", "ur5_joint1.", 1))
    text = refused(tmp_path, FileFormatError, default_trajectory_file, log_dir=log_dir)
    assert text.startswith(f"{csv}:1:") and "header" in text


def test_a_log_with_a_bad_number_is_refused_naming_line_and_column(default_trajectory_file, execution_log, tmp_path):
    log_dir = tmp_path / "log"
    shutil.copytree(execution_log, log_dir)
    csv = log_dir / "joints.csv"
    lines = csv.read_text().split("\n")
    cells = lines[3].split(",")
    cells[len(cells) // 2] = "x"  # a .meas column
    lines[3] = ",".join(cells)
    csv.write_text("\n".join(lines))
    text = refused(tmp_path, FileFormatError, default_trajectory_file, log_dir=log_dir)
    assert text.startswith(f"{csv}:4: column '") and "not a number" in text


def test_a_log_without_its_summary_is_refused(default_trajectory_file, execution_log, tmp_path):
    log_dir = tmp_path / "log"
    shutil.copytree(execution_log, log_dir)
    (log_dir / "summary.json").unlink()
    assert "not found" in refused(tmp_path, FileFormatError, default_trajectory_file, log_dir=log_dir)


def test_a_bad_plan_is_refused(default_trajectory_file, default_plan_file, tmp_path):
    plan = json.loads(default_plan_file.read_text())
    plan["segments"][2]["derived"] = [[0.0, 0.1]]
    bad = tmp_path / "plan.json"
    bad.write_text(json.dumps(plan))
    assert "segments[2].derived" in refused(tmp_path, FileFormatError, default_trajectory_file, plan_path=bad)


def test_a_stopped_run_with_an_unmeasured_figure_is_an_error_diagnostic_with_null(default_trajectory_file,
                                                                                  execution_log, tmp_path):
    log_dir = tmp_path / "log"
    shutil.copytree(execution_log, log_dir)
    summary = json.loads((log_dir / "summary.json").read_text())
    summary["stop_reason"] = "fault: panda_joint4 following error"
    summary["stop"] = {**summary["stop"], "reason": "fault", "joint": "panda_joint4"}
    summary["max_following_error"][3] = float("nan")  # as drivers.execute writes a joint never answered
    (log_dir / "summary.json").write_text(json.dumps(summary))
    topics = read_bag(write_bag(default_trajectory_file, tmp_path / "out.mcap", log_dir=log_dir).path)
    (status,) = topics["/diagnostics"][0][2].status
    assert status.level == 2 and status.message == summary["stop_reason"]
    shown = json.loads(topics["/pbd/execution/summary"][0][2].data)
    assert shown["max_following_error"][3] is None and shown["max_following_error"][0] > 0


def test_once_only_topics_are_latched_and_the_file_carries_its_rosbag2_metadata(bag):
    from ruamel.yaml import YAML

    with bag.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        channels = summary.channels.values()
        records = {m.name: m.metadata for m in reader.iter_metadata()}
    for c in channels:
        qos = YAML(typ="safe").load(c.metadata["offered_qos_profiles"])
        if c.topic.startswith("/pbd/joint_states/") or c.topic in ("/pbd/execution/summary", "/diagnostics"):
            assert qos == []
        else:
            assert [(q["durability"], q["reliability"], q["depth"]) for q in qos] == [("transient_local", "reliable", 1)]
    info = YAML(typ="safe").load(records["rosbag2"]["serialized_metadata"])
    assert info["storage_identifier"] == "mcap" and info["message_count"] == summary.statistics.message_count > 2000


def test_pbd_export_writes_the_bag_and_refuses_to_replace_it_in_one_line(default_trajectory_file, tmp_path, capsys):
    from command import main

    bag = tmp_path / "run.mcap"
    assert main(["export", str(default_trajectory_file), "--bag", str(bag)]) == 0
    out = capsys.readouterr().out
    assert f"wrote {bag}" in out and "/pbd/joint_states/commanded" in out and bag.is_file()
    assert main(["export", str(default_trajectory_file), "--bag", str(bag)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pbd export: ") and "never overwritten" in err[0]
