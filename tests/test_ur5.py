"""The second arm: the default plan retargeted onto a UR5 (config/robots/ur5.toml, a 6-DoF arm
from example-robot-data with a spindle gripper mounted on its bare flange by [tool]), previewed,
and executed on its virtual CiA 402 drives (config/drives/ur5_cia402.toml), under the Panda's
requirements: IK error <= 0.1 mm / 0.1 deg, deviation from the plan <= 0.5 mm / 0.5 deg, every
joint within its limits less the margin, no collision and at least the collision margin of
clearance, manipulability above the config's floor, and a virtual execution that completes.

The deviation is measured by a forward kinematics built here from example-robot-data's own UR5
(the flange frame, times T_flange_tcp read from the TOML), not by robot.tool's model.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from pbd import pipeline
from pbd.errors import ConfigError
from pbd.io.trajectory import read_trajectory
from robot.config import load_robot_config, robot_config_from_dict
from robot.kinematics import RobotModel
from robot.timing import finite_difference_peaks, max_velocity_curve, profile_times, topp
from test_robot import _distance_to_polyline, commanded_path  # the Panda's measure of the deviation from the plan

ROOT = Path(__file__).resolve().parent.parent
UR5_TOML = ROOT / "config" / "robots" / "ur5.toml"
UR5_DRIVES = ROOT / "config" / "drives" / "ur5_cia402.toml"
DATASHEET_SPEED = math.radians(180.0)  # [rad/s] every UR5 joint (Universal Robots' datasheet)


@pytest.fixture(scope="module")
def ur5() -> RobotModel:
    return RobotModel(load_robot_config(UR5_TOML))


@pytest.fixture(scope="module")
def retargeted(task, default_plan_file, tmp_path_factory):
    """The default plan on the UR5: (the pipeline's Retargeting, the trajectory file)."""
    out = tmp_path_factory.mktemp("ur5") / "ur5.csv"
    res = pipeline.retarget(task, default_plan_file, robot=pipeline.robot_config(UR5_TOML), out=out)
    return res, out


def _toml(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def _independent_cspace(traj) -> tuple[np.ndarray, np.ndarray]:
    """(y, z, theta, delta) and the out-of-plane offset [m] of every sample, by example-robot-data's
    UR5 (its flange frame) and the TOML's T_flange_tcp, task frame, grasp and gripper map."""
    import example_robot_data

    raw = _toml(UR5_TOML)
    robot = example_robot_data.load(raw["robot"]["example_robot_data"])
    model, data = robot.model, robot.model.createData()
    flange = model.getFrameId(raw["tool"]["flange"])
    idx = [model.joints[model.getJointId(j)].idx_q for j in traj.joints[:-1]]
    T_flange_tcp = np.array(raw["tool"]["tcp"])
    Tt, G = np.array(raw["placement"]["task_frame"]), np.array(raw["placement"]["grasp"])
    out, off = [], []
    for q in traj.positions:
        full = pin.neutral(model)
        full[idx] = q[:-1]
        pin.framesForwardKinematics(model, data, full)
        Tb = np.linalg.inv(Tt) @ data.oMf[flange].homogeneous @ T_flange_tcp @ np.linalg.inv(G)
        delta = (q[-1] - raw["gripper"]["offset"]) / raw["gripper"]["scale"]
        out.append([Tb[1, 3], Tb[2, 3], math.atan2(Tb[2, 1], Tb[1, 1]), delta])
        off.append(abs(Tb[0, 3]))
    return np.array(out), np.array(off)


# --- configuration ------------------------------------------------------------------------------------


def test_embedded_ur5_configs_are_the_repository_ones():
    assert (ROOT / "robot" / "data" / "ur5.toml").read_text() == UR5_TOML.read_text()
    assert (ROOT / "drivers" / "data" / "ur5_cia402.toml").read_text() == UR5_DRIVES.read_text()


def test_an_embedded_robot_config_is_found_by_the_robots_name():
    from robot.config import embedded_robot_path

    for name in ("panda", "ur5"):
        assert load_robot_config(embedded_robot_path(name)).model.name == name
    assert embedded_robot_path("kuka_iiwa") is None and embedded_robot_path("../data/ur5") is None


def test_the_ur5_has_six_arm_joints_and_the_added_jaw_within_the_datasheet(ur5):
    assert ur5.joints[:6] == ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                              "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
    assert ur5.gripper_joint == "spindle_gripper_jaw" and ur5.n_joints == 7
    assert np.allclose(ur5.upper[:6], [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi])  # the URDF
    assert np.allclose(ur5.lower[:6], -ur5.upper[:6])
    assert np.all(ur5.velocity[:6] <= DATASHEET_SPEED) and np.all(ur5.velocity[:6] >= 0.9 * DATASHEET_SPEED)
    assert (ur5.lower[6], ur5.upper[6]) == pytest.approx((0.0, 0.0425))
    assert ur5.velocity[6] == pytest.approx(0.075, rel=1e-6)
    # The TCP is 150 mm out of the flange along its z axis (T_flange_tcp).
    q = np.r_[ur5.posture, 0.03]
    flange = ur5.model.getFrameId("tool0")
    pin.framesForwardKinematics(ur5.model, ur5.data, ur5.full(q))
    rel = ur5.data.oMf[flange].inverse() * ur5.tcp_pose(q)
    assert np.allclose(rel.translation, [0.0, 0.0, 0.150], atol=1e-12) and np.allclose(rel.rotation, np.eye(3))


def test_the_drives_config_carries_the_robot_configs_limits(ur5):
    drives = pipeline.drives_config(UR5_DRIVES)
    assert drives.names == ur5.joints
    assert len({j.node_id for j in drives.joints}) == 7
    assert np.allclose(drives.limits("lower"), ur5.lower, atol=1e-4)
    assert np.allclose(drives.limits("upper"), ur5.upper, atol=1e-4)
    assert np.allclose(drives.limits("velocity"), ur5.velocity, rtol=1e-6)
    assert np.allclose(drives.limits("acceleration"), ur5.acceleration)
    assert np.allclose(drives.limits("jerk"), ur5.jerk)


def test_a_tool_body_of_an_unknown_shape_or_a_missing_flange_is_a_config_error():
    data = _toml(UR5_TOML)
    data["tool"]["bodies"][0]["shape"] = "cone"
    with pytest.raises(ConfigError, match=r"bodies\[0\]\.shape.*cone"):
        robot_config_from_dict(data, "x.toml")
    data = _toml(UR5_TOML)
    data["tool"]["bodies"][1]["size"] = [0.02, 0.09]
    with pytest.raises(ConfigError, match=r"bodies\[1\]\.size.*box needs 3"):
        robot_config_from_dict(data, "x.toml")
    data = _toml(UR5_TOML)
    data["tool"]["joint"] = "another_jaw"
    with pytest.raises(ConfigError, match=r"\[tool\].*joint.*\[gripper\] joint"):
        robot_config_from_dict(data, "x.toml")
    data = _toml(UR5_TOML)
    data["tool"]["flange"] = "no_such_flange"
    with pytest.raises(ConfigError, match="no_such_flange.*not a frame"):
        RobotModel(robot_config_from_dict(data, "x.toml"))


def test_the_posture_pull_has_no_room_on_six_joints(ur5):
    """Six joints for a six-dimensional pose: the null-space projector is (numerically) zero, so
    the posture gain changes the solution by nothing measurable."""
    from robot.ik import IKSolver

    target = pin.SE3(ur5.placement.tcp_poses(np.array([0.3, 0.25, 0.2, 0.0])))
    seed = ur5.posture + 0.05
    pulled = IKSolver(ur5).solve(target, seed)
    free = IKSolver(RobotModel(replace(ur5.config, ik=replace(ur5.config.ik, posture_gain=0.0)))).solve(target, seed)
    assert pulled.converged and free.converged
    assert np.abs(pulled.q_arm - free.q_arm).max() <= 1e-9


def test_the_collision_checker_sees_the_gripper_in_a_support(ur5, task):
    from robot.collision import CollisionChecker
    from robot.ik import IKSolver

    checker = CollisionChecker(ur5, task)
    ik = IKSolver(ur5)
    # The TCP 10 mm inside the bottom support, upright: the gripper's fingers are in it.
    res = ik.solve(pin.SE3(ur5.placement.tcp_poses(np.array([0.5, 0.213 - 0.085 - 0.01, 0.0, 0.0]))), ur5.posture, 400)
    assert res.converged
    hits = checker.collisions(np.r_[res.q_arm, 0.03])
    assert any("spindle_gripper_fingers" in h.first + h.second and "support_bottom" in h.first + h.second for h in hits)
    # Beside the holder nothing touches.
    res = ik.solve(pin.SE3(ur5.placement.tcp_poses(np.array([0.15, 0.25, 0.0, 0.0]))), ur5.posture, 400)
    assert res.converged and checker.collisions(np.r_[res.q_arm, 0.03]) == []


def test_the_gripper_is_checked_against_the_arms_own_links(ur5, task):
    from robot.collision import CollisionChecker

    cm = ur5.collision_model
    wrist_3 = ur5.model.getJointId("wrist_3_joint")
    tool = {k for k, g in enumerate(cm.geometryObjects) if g.name.startswith("spindle_gripper_")}
    assert len(tool) == 2
    links = {k for k, g in enumerate(cm.geometryObjects) if k not in tool and g.parentJoint != wrist_3}
    for k in tool:
        paired = {p.first if p.second == k else p.second for p in cm.collisionPairs if k in (p.first, p.second)}
        assert paired == links  # every link not on the flange's joint, as the URDF's ee_link is
    # Wrist folded back onto the forearm: the gripper is inside it.
    hits = CollisionChecker(ur5, task).collisions(np.array([0.67, 1.44, 0.14, 2.73, 1.98, -3.12, 0.03]))
    assert any({h.first, h.second} == {"forearm_link_0", "spindle_gripper_housing"} for h in hits)


# --- the default plan on the UR5 -------------------------------------------------------------------------


def test_ur5_trajectory_follows_the_plan_and_its_seating_press(retargeted, default_plan_file, task):
    _, path = retargeted
    traj = read_trajectory(path)
    assert traj.meta["robot"]["model"] == "ur5" and traj.joints[-1] == "spindle_gripper_jaw"
    plan = commanded_path(default_plan_file, task, UR5_TOML)
    q, off = _independent_cspace(traj)
    dpos, dang = _distance_to_polyline(q, plan)
    assert dpos.max() <= 0.5e-3, dpos.max()
    assert math.degrees(dang.max()) <= 0.5
    assert off.max() < 1e-6
    assert np.allclose(q[0, :3], plan[0, :3], atol=1e-6) and np.allclose(q[-1, :3], plan[-1, :3], atol=1e-6)
    # delta through the jaw (offset + scale delta): the plan's at both ends, never beyond its range
    assert np.allclose(q[[0, -1], 3], plan[[0, -1], 3], atol=1e-6)
    assert plan[:, 3].min() - 1e-6 <= q[:, 3].min() and q[:, 3].max() <= plan[:, 3].max() + 1e-6


def test_ur5_ik_error_and_deviation_within_the_requirement(retargeted):
    rep = retargeted[0].report
    assert rep.ik_position_error <= 1e-4 and math.degrees(rep.ik_angle_error) <= 0.1
    assert rep.max_position_deviation <= 0.5e-3 and math.degrees(rep.max_angle_deviation) <= 0.5
    assert rep.max_joint_step <= 0.05


def test_ur5_trajectory_keeps_every_limit(retargeted, ur5):
    traj = read_trajectory(retargeted[1])
    v, a, j = finite_difference_peaks(traj.positions, traj.rate_hz)
    assert np.all(v <= ur5.velocity * (1 + 1e-6))
    assert np.all(a <= ur5.acceleration * (1 + 1e-6))
    assert np.all(j <= ur5.jerk * (1 + 1e-6))
    assert np.allclose(traj.velocities[[0, -1]], 0.0)
    lo, hi = ur5.lower + ur5.margin - 1e-9, ur5.upper - ur5.margin + 1e-9
    assert np.all((traj.positions >= lo) & (traj.positions <= hi))


def test_ur5_stays_clear_and_away_from_its_singularities(retargeted, ur5):
    rep = retargeted[0].report
    assert rep.min_clearance >= ur5.config.collision.margin
    assert rep.min_manipulability >= ur5.config.ik.min_manipulability
    Q = read_trajectory(retargeted[1]).positions
    # Wrist 2 at 0 or pi aligns wrists 1 and 3; the elbow at 0 is stretched out: both well away.
    assert np.abs(np.sin(Q[:, 4])).min() >= 0.7
    assert np.abs(np.sin(Q[:, 2])).min() >= 0.5
    # The wrist centre stays away from the base's axis (shoulder singularity): over 0.2 m.
    ur5_data = ur5.model.createData()
    wrist = ur5.model.getJointId("wrist_2_joint")
    radii = []
    for q in Q[::50]:
        pin.forwardKinematics(ur5.model, ur5_data, ur5.full(q))
        radii.append(np.hypot(*ur5_data.oMi[wrist].translation[:2]))
    assert min(radii) >= 0.2


def test_ur5_duration_near_the_time_optimal_bound(retargeted, ur5, task, default_plan_file):
    """No motion within the velocity and acceleration limits (and the same contact speed caps)
    beats the phase-plane time-optimal profile of the same joint path; the jerk-limited time law
    stays within 1.25 times it (the requirement against toppra, tools/bench_retarget.py)."""
    from pbd.plan.path_smoothing import smooth_path
    from robot.retarget import solve_waypoints, speed_caps
    from robot.timing import JointLimits, JointPath

    res = retargeted[0]
    plan = commanded_path(default_plan_file, task, UR5_TOML)
    ik = ur5.config.ik
    # The joint path retargeting timed: the same smoothing, the same IK.
    waypoints, s = smooth_path(plan, ik.path_tolerance, ik.waypoint_spacing, task.metric_weights)
    assert len(waypoints) == res.report.waypoints
    path = JointPath(s, solve_waypoints(ur5, waypoints)[0])
    cap, _ = speed_caps(ur5, task, waypoints, s, False)
    limits = JointLimits(ur5.velocity, ur5.acceleration, ur5.jerk)
    qs, qss, qsss = path.d1(s), path.d2(s), path.d3(s)
    mvc = max_velocity_curve(qs, qss, qsss, limits, 1.0, cap, jerk_share=1e9)
    bound = profile_times(s, topp(s, qs, qss, mvc, limits.acceleration))[-1]
    assert 0.98 * bound <= res.report.duration <= 1.25 * bound, (res.report.duration, bound)


def test_ur5_preview_and_virtual_execution_complete(retargeted, task, tmp_path):
    _, path = retargeted
    vis, frames = pipeline.preview(task, path, html=tmp_path / "p.html")
    traj = read_trajectory(path)
    assert frames >= traj.duration * 30 * 0.9  # 30 frames a second
    assert (tmp_path / "p.html").stat().st_size > 100_000  # the UR5's meshes are inside
    run = pipeline.execute(traj, pipeline.drives_config(UR5_DRIVES), log=tmp_path / "exec")
    assert pipeline.completed(run.result.stop)
    summary = run.result.summary()
    drives = pipeline.drives_config(UR5_DRIVES)
    assert summary["cycles"] >= traj.duration * drives.protocol.rate_hz
    # every joint within its drive's following-error window, and well within the path tolerance
    assert np.all(np.array(summary["max_following_error"]) <= drives.limits("following_error_window"))
    joints = (tmp_path / "exec" / "joints.csv").read_text().splitlines()[0]
    assert all(name in joints for name in traj.joints)


def test_a_ur5_trajectory_previews_as_the_ur5_from_any_directory(retargeted, task, tmp_path, monkeypatch):
    """The sidecar names its robot config by an absolute path, and a preview that cannot find
    that file falls back to the embedded config of the robot's name, not to the Panda."""
    _, path = retargeted
    meta = read_trajectory(path).meta
    assert Path(meta["robot_config"]).is_absolute() and Path(meta["robot_config"]).is_file()
    monkeypatch.chdir(tmp_path)
    _, frames = pipeline.preview(task, path)
    assert frames > 0
    moved = tmp_path / "moved.csv"
    moved.write_text(path.read_text())
    sidecar = json.loads(path.with_suffix(".json").read_text())
    sidecar["robot_config"] = "config/robots/ur5.toml"  # relative to a directory this is not
    moved.with_suffix(".json").write_text(json.dumps(sidecar))
    _, again = pipeline.preview(task, moved)
    assert again == frames
