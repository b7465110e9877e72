"""Robot side: configuration, kinematic contract, IK, collision bodies, time law,
the trajectory format, and `pbd retarget` verified independently of the code that wrote it."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from command import main
from pbd.errors import ConfigError, RetargetError, TrajectoryFormatError
from pbd.io.trajectory import JointTrajectory, read_trajectory, write_trajectory
from robot.collision import CollisionChecker, prisms, triangulate
from robot.config import default_robot_path, load_robot_config, robot_config_from_dict
from robot.ik import IKSolver
from robot.placement import TaskPlacement, task_body_poses
from robot.timing import JointLimits, JointPath, finite_difference_peaks, max_velocity_curve, profile_times, \
    time_parameterise, topp

ROOT = Path(__file__).resolve().parent.parent
PANDA_TOML = ROOT / "config" / "robots" / "panda.toml"


def _toml(path: Path) -> dict:
    import tomllib

    return tomllib.loads(path.read_text())


# --- configuration ---------------------------------------------------------------------------------


def test_embedded_robot_config_is_the_repository_one():
    assert default_robot_path().read_text() == PANDA_TOML.read_text()


def test_robot_config_rejects_unknown_keys_and_bad_transforms():
    data = _toml(PANDA_TOML)
    data["limits"]["top_speed"] = 3.0
    with pytest.raises(ConfigError, match=r"\[limits\].*unknown key.*top_speed"):
        robot_config_from_dict(data, "x.toml")
    data = _toml(PANDA_TOML)
    data["placement"]["grasp"][0][0] = 2.0
    with pytest.raises(ConfigError, match="grasp.*not a rigid transform"):
        robot_config_from_dict(data, "x.toml")
    data = _toml(PANDA_TOML)
    data["limits"]["jerk"] = [1.0, -2.0]
    with pytest.raises(ConfigError, match="jerk"):
        robot_config_from_dict(data, "x.toml")


def test_robot_model_joints_and_limits(panda):
    assert panda.joints == [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1"]
    assert np.allclose(panda.velocity[:7], [2.175] * 4 + [2.61] * 3)  # the URDF's limits
    q = np.r_[panda.posture, 0.02]
    full = panda.full(q)
    assert full[panda.mimic_idx_q[0]] == pytest.approx(0.02)  # the second finger mimics the first


def test_a_wrong_joint_count_in_the_limits_is_a_config_error():
    from robot.kinematics import RobotModel

    data = _toml(PANDA_TOML)
    data["limits"]["acceleration"] = data["limits"]["acceleration"][:-1]
    with pytest.raises(ConfigError, match="acceleration has 7 values.*8 trajectory joints"):
        RobotModel(robot_config_from_dict(data, "x.toml", ROOT))


# --- kinematic contract ------------------------------------------------------------------------------

angles = st.floats(-1.5, 1.5)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.0, 0.8), angles, st.floats(-0.002, 0.03))
def test_contract_round_trip(y, z, theta, delta):
    cfg = load_robot_config(PANDA_TOML)
    p = TaskPlacement(cfg.placement.task_frame, cfg.placement.grasp, cfg.gripper.offset, cfg.gripper.scale)
    q = np.array([y, z, theta, delta])
    T = p.tcp_poses(q)
    back, off = p.cspace(T, p.gripper_positions(q))
    assert np.allclose(back, q, atol=1e-12)
    assert np.allclose(off, 0.0, atol=1e-7)


def test_contract_is_the_spec_formula():
    """T_task_body: rotation theta about task x, translation (0, y, z); a body point (u, v)
    lands at (y, z) + R(theta) (u, v) in the task plane (task-geometry.md)."""
    q = np.array([0.3, 0.2, 0.4, 0.0])
    T = task_body_poses(q)
    u, v = 0.01, 0.1
    p = T @ np.array([0.0, u, v, 1.0])
    c, s = math.cos(0.4), math.sin(0.4)
    assert np.allclose(p[:3], [0.0, 0.3 + c * u - s * v, 0.2 + s * u + c * v])


# --- IK --------------------------------------------------------------------------------------------


def test_ik_error_jacobian_matches_finite_differences(panda):
    ik = IKSolver(panda)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = panda.posture + rng.uniform(-0.3, 0.3, 7)
        T_des = pin.SE3(panda.tcp_pose(np.r_[panda.posture + rng.uniform(-0.3, 0.3, 7), 0.0]))
        e, J = ik.error(q, T_des)
        h = 1e-6
        fd = np.empty_like(J)
        for k in range(7):
            dq = np.zeros(7)
            dq[k] = h
            fd[:, k] = (ik.error(q + dq, T_des)[0] - ik.error(q - dq, T_des)[0]) / (2 * h)
        assert np.allclose(J, fd, atol=1e-6), np.abs(J - fd).max()


def test_ik_reaches_poses_of_known_configurations(panda):
    ik = IKSolver(panda)
    rng = np.random.default_rng(1)
    for _ in range(10):
        q_true = np.clip(panda.posture + rng.uniform(-0.4, 0.4, 7), ik.lo, ik.hi)
        T = panda.tcp_pose(np.r_[q_true, 0.0])
        res = ik.solve(pin.SE3(T), np.clip(q_true + rng.uniform(-0.1, 0.1, 7), ik.lo, ik.hi))
        assert res.converged
        got = panda.tcp_pose(np.r_[res.q_arm, 0.0])
        assert np.linalg.norm(pin.log6(got.actInv(T)).vector) < 1e-8


# --- collision bodies ---------------------------------------------------------------------------------


def _area(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_triangulation_of_the_supports_matches_shapely(task):
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    for s in task.supports:
        poly = s.polygon.vertices
        tris = triangulate(poly)
        assert len(tris) == len(poly) - 2
        union = unary_union([Polygon(poly[t]) for t in tris])
        assert union.symmetric_difference(Polygon(poly)).area < 1e-12
        assert sum(_area(poly[t]) for t in tris) == pytest.approx(_area(poly), rel=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.2, 1.0), min_size=5, max_size=12))
def test_triangulation_of_star_shaped_polygons(radii):
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    ang = np.linspace(0, 2 * np.pi, len(radii), endpoint=False)
    poly = np.column_stack([np.cos(ang), np.sin(ang)]) * np.asarray(radii)[:, None]
    tris = triangulate(poly)
    union = unary_union([Polygon(poly[t]) for t in tris])
    assert union.symmetric_difference(Polygon(poly)).area < 1e-9
    assert sum(_area(poly[t]) for t in tris) == pytest.approx(_area(poly), rel=1e-9)


def test_prisms_extrude_about_the_task_plane(task):
    pieces = prisms(task.supports[0].polygon.vertices, 0.02)
    for p in pieces:
        assert set(np.round(p[:, 0], 12)) == {-0.01, 0.01}


def test_collision_checker_sees_the_hand_in_a_support(panda, task):
    checker = CollisionChecker(panda, task)
    ik = IKSolver(panda)
    # The TCP 10 mm inside the bottom support, upright: the fingers are in the support.
    T = pin.SE3(panda.placement.tcp_poses(np.array([0.5, 0.213 - 0.085 - 0.01, 0.0, 0.0])))
    res = ik.solve(T, panda.posture, 400)
    assert res.converged
    hits = checker.collisions(np.r_[res.q_arm, 0.03])
    assert any("support_bottom" in (h.first + h.second) for h in hits)
    # Beside the holder nothing touches.
    T = pin.SE3(panda.placement.tcp_poses(np.array([0.15, 0.25, 0.0, 0.0])))
    res = ik.solve(T, panda.posture, 400)
    assert res.converged
    assert checker.collisions(np.r_[res.q_arm, 0.03]) == []
    d, _ = checker.clearance(np.r_[res.q_arm, 0.03])
    assert d > 0


# --- time law -----------------------------------------------------------------------------------------


def _random_path(seed: int, n: int = 400):
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 0.3, n)
    k = rng.normal(size=(4, 3))
    Q = np.column_stack([np.sin(2 * np.pi * (k[i, 0] * s / 0.3 + k[i, 1])) * 0.3 * k[i, 2] for i in range(4)])
    return JointPath(s, Q)


LIMITS = JointLimits(np.array([1.0, 1.5, 2.0, 0.5]), np.array([5.0, 8.0, 10.0, 3.0]),
                     np.array([2000.0, 3000.0, 4000.0, 500.0]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_time_law_keeps_the_limits_and_the_path(seed):
    path = _random_path(seed)
    cap = np.full(len(path.s), np.inf)
    cap[100:200] = 0.05  # a contact stretch
    tp = time_parameterise(path, LIMITS, cap, 500.0)
    v, a, j = finite_difference_peaks(tp.positions, 500.0)
    assert np.all(v <= LIMITS.velocity * (1 + 1e-9))
    assert np.all(a <= LIMITS.acceleration * (1 + 1e-9))
    assert np.all(j <= LIMITS.jerk * (1 + 1e-9))
    assert np.all(np.diff(tp.s) >= -1e-12)  # never backs up along the path
    assert np.allclose(tp.positions[0], path.Q[0]) and np.allclose(tp.positions[-1], path.Q[-1])
    assert np.allclose(tp.velocities[[0, -1]], 0.0)
    sdot = np.gradient(tp.s, tp.t)
    inside = (tp.s > path.s[101]) & (tp.s < path.s[199])
    assert np.all(sdot[inside] <= 0.05 * 1.01)
    # Every sample lies on the path (the time law only moves along s).
    assert np.allclose(tp.positions, path(tp.s), atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_time_law_is_near_the_time_optimal_bound(seed):
    """No trajectory within the velocity and acceleration limits beats the time-optimal profile;
    the jerk-limited one should not lose much to it."""
    path = _random_path(seed)
    s = path.s
    qs, qss, qsss = path.d1(s), path.d2(s), path.d3(s)
    cap = np.full(len(s), np.inf)
    mvc = max_velocity_curve(qs, qss, qsss, LIMITS, 1.0, cap, jerk_share=1e9)
    bound = profile_times(s, topp(s, qs, qss, mvc, LIMITS.acceleration))[-1]
    tp = time_parameterise(path, LIMITS, cap, 500.0)
    assert bound * 0.98 <= tp.duration <= bound * 1.6


# --- trajectory format ----------------------------------------------------------------------------------


def _traj(n=50):
    t = np.arange(n) / 500.0
    P = np.column_stack([np.sin(t), np.cos(t), 0.01 * t])
    V = np.column_stack([np.cos(t), -np.sin(t), 0.01 + 0 * t])
    return JointTrajectory(["a", "b", "g"], 500.0, t, P, V, {"robot": {"model": "x"}})


def test_trajectory_round_trip(tmp_path):
    tr = _traj()
    write_trajectory(tr, tmp_path / "tr.csv")
    back = read_trajectory(tmp_path / "tr.csv")
    assert back.joints == tr.joints and back.rate_hz == 500.0
    assert np.allclose(back.positions, tr.positions, atol=1e-11)
    assert np.allclose(back.velocities, tr.velocities, atol=1e-11)
    assert back.meta["robot"] == {"model": "x"}
    header = (tmp_path / "tr.csv").read_text().splitlines()[0]
    assert header == "t,a,b,g,a.v,b.v,g.v"


def test_trajectory_writer_refuses_non_finite(tmp_path):
    tr = _traj()
    tr.positions[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        write_trajectory(tr, tmp_path / "tr.csv")
    assert not (tmp_path / "tr.csv").exists()


@pytest.mark.parametrize("edit, match", [
    (lambda lines: lines[:1] + lines[2:], r"samples but the sidecar records"),
    (lambda lines: [lines[0].replace("b.v", "c.v")] + lines[1:], r":1: header"),
    (lambda lines: lines[:5] + [lines[5].replace(lines[5].split(",")[0], "0.5", 1)] + lines[6:], r":6: column 't'"),
    (lambda lines: lines[:7] + [lines[7].replace(lines[7].split(",")[2], "inf", 1)] + lines[8:], r":8: column 'b'.*non-finite"),
    (lambda lines: lines[:9] + [lines[9] + ",1"] + lines[10:], r":10: 8 fields"),
])
def test_trajectory_reader_rejects_bad_files(tmp_path, edit, match):
    write_trajectory(_traj(), tmp_path / "tr.csv")
    p = tmp_path / "tr.csv"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(edit(lines)) + "\n")
    with pytest.raises(TrajectoryFormatError, match=match):
        read_trajectory(p)


# --- retargeting, verified independently ---------------------------------------------------------------


@pytest.fixture(scope="module")
def retargeted(default_plan_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("retarget") / "traj.csv"
    assert main(["retarget", str(default_plan_file), "--robot", str(PANDA_TOML), "--out", str(out)]) == 0
    return out


def commanded_path(plan_file: Path, task, robot_toml: Path) -> np.ndarray:
    """What retargeting is to follow (n, 4): the plan's command and its seating press into the
    plan's goal (pbd.plan.seating, by the robot config's [compliance]) on the holder fit the plan
    carries (read independently of pbd.plan.planner.read_plan: the polygons as written)."""
    from pbd.learn.evaluation import with_polygons
    from pbd.plan.seating import with_press
    from pbd.verify.campaign import seating_of

    plan = json.loads(Path(plan_file).read_text())
    holder = with_polygons(task, plan["holder_geometry"])
    seating = seating_of(load_robot_config(robot_toml).compliance)
    return with_press(np.array(plan["command"]), holder, plan["goal"], seating)[0]


def _fk_cspace(meta, traj):
    """Forward kinematics back to (y, z, theta, delta) with a model built here from the
    trajectory's own sidecar (robot name, TCP frame, task frame, grasp, gripper map)."""
    import example_robot_data

    robot = example_robot_data.load(meta["robot"]["urdf"])
    model, data = robot.model, robot.model.createData()
    fid = model.getFrameId(meta["robot"]["tcp_frame"])
    idx = [model.joints[model.getJointId(j)].idx_q for j in traj.joints]
    Tt, G = np.array(meta["task_frame"]), np.array(meta["grasp"])
    out, tilt = [], []
    for q in traj.positions:
        full = pin.neutral(model)
        full[idx] = q
        pin.framesForwardKinematics(model, data, full)
        Tb = np.linalg.inv(Tt) @ data.oMf[fid].homogeneous @ np.linalg.inv(G)
        y, z, theta = Tb[1, 3], Tb[2, 3], math.atan2(Tb[2, 1], Tb[1, 1])
        delta = (q[-1] - meta["gripper"]["offset"]) / meta["gripper"]["scale"]
        out.append([y, z, theta, delta])
        tilt.append(abs(Tb[0, 3]))
    return np.array(out), np.array(tilt)


def _distance_to_polyline(points, poly):
    """Exact distance (y, z) and theta gap from each point to the nearest point of a polyline in
    the (y, z, 0.1 theta) metric, by projecting onto every segment (vectorised)."""
    w = np.array([1.0, 1.0, 0.1])
    a, b = poly[:-1, :3] * w, poly[1:, :3] * w
    p = points[:, None, :3] * w
    d = b - a
    L2 = np.maximum((d * d).sum(-1), 1e-30)
    t = np.clip(((p - a) * d).sum(-1) / L2, 0.0, 1.0)
    near = a + t[..., None] * d
    dist = np.linalg.norm(p - near, axis=-1)
    k = dist.argmin(axis=1)
    best = near[np.arange(len(points)), k] / w
    return np.hypot(*(points[:, :2] - best[:, :2]).T), np.abs(points[:, 2] - best[:, 2])


def test_retargeted_trajectory_follows_the_plan_and_its_seating_press(retargeted, default_plan_file, task):
    traj = read_trajectory(retargeted)
    meta = traj.meta
    plan = commanded_path(default_plan_file, task, PANDA_TOML)
    # Resample the written trajectory between its samples (cubic, from the written positions
    # and velocities) as an executor would, then FK back to C-space.
    from scipy.interpolate import CubicHermiteSpline

    spline = CubicHermiteSpline(traj.t, traj.positions, traj.velocities, axis=0)
    tt = np.linspace(0.0, traj.duration, 3 * len(traj.t))
    resampled = JointTrajectory(traj.joints, traj.rate_hz, tt, spline(tt), spline(tt, 1))
    for tr in (traj, resampled):
        q, tilt = _fk_cspace(meta, tr)
        dpos, dang = _distance_to_polyline(q, plan)
        assert dpos.max() <= 0.5e-3, dpos.max()
        assert np.degrees(dang.max()) <= 0.5
        assert tilt.max() < 1e-6
    q, _ = _fk_cspace(meta, traj)
    assert np.allclose(q[0, :3], plan[0, :3], atol=1e-6) and np.allclose(q[-1, :3], plan[-1, :3], atol=1e-6)


def test_retargeted_trajectory_keeps_every_limit(retargeted, panda):
    traj = read_trajectory(retargeted)
    lim = traj.meta["limits"]
    v, a, j = finite_difference_peaks(traj.positions, traj.rate_hz)
    assert np.all(v <= np.array(lim["velocity"]) * (1 + 1e-6))
    assert np.all(a <= np.array(lim["acceleration"]) * (1 + 1e-6))
    assert np.all(j <= np.array(lim["jerk"]) * (1 + 1e-6))
    assert np.allclose(traj.velocities[[0, -1]], 0.0)
    lo, hi = panda.lower + panda.margin - 1e-9, panda.upper - panda.margin + 1e-9
    assert np.all((traj.positions >= lo) & (traj.positions <= hi))
    rep = traj.meta["report"]
    assert rep["ik_position_error"] <= 1e-4 and math.degrees(rep["ik_angle_error"]) <= 0.1
    assert rep["max_joint_step"] <= 0.05
    assert rep["min_clearance"] >= panda.config.collision.margin


def test_contact_stretches_respect_the_contact_speed(retargeted, default_plan_file, task, panda):
    from robot.retarget import contact_mask

    traj = read_trajectory(retargeted)
    q, _ = _fk_cspace(traj.meta, traj)
    tcp = panda.placement.tcp_poses(q)[:, :3, 3]
    speed = np.linalg.norm(np.diff(tcp, axis=0), axis=1) * traj.rate_hz
    near = contact_mask(task, q, panda.config.limits.contact_distance)
    both = near[1:] & near[:-1]
    assert both.sum() > 100
    assert speed[both].max() <= panda.config.limits.contact_speed * (1 + 1e-3)


def test_reduced_speed_mode(default_plan_file, tmp_path, panda):
    out = tmp_path / "slow.csv"
    assert main(["retarget", str(default_plan_file), "--out", str(out), "--reduced-speed"]) == 0
    traj = read_trajectory(out)
    q, _ = _fk_cspace(traj.meta, traj)
    tcp = panda.placement.tcp_poses(q)[:, :3, 3]
    speed = np.linalg.norm(np.diff(tcp, axis=0), axis=1) * traj.rate_hz
    assert speed.max() <= 0.25 * (1 + 1e-3)
    assert traj.meta["report"]["mode"] == "reduced-speed"


def test_unreachable_placement_is_one_line_and_exit_2(default_plan_file, tmp_path, capsys):
    text = PANDA_TOML.read_text().replace("[-1.0,  0.0, 0.0, 0.45]", "[-1.0,  0.0, 0.0, 1.45]")
    assert text != PANDA_TOML.read_text()
    cfg = tmp_path / "far.toml"
    cfg.write_text(text)
    out = tmp_path / "traj.csv"
    assert main(["retarget", str(default_plan_file), "--robot", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "waypoint 0 " in err[0] and "unreachable" in err[0] and "TCP target" in err[0]
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_a_plan_whose_own_check_finds_its_command_in_the_supports_is_not_retargeted(default_plan_file, tmp_path,
                                                                                      capsys):
    """pbd denoise keeps the least bad command when none passes its check (it warns, and its
    report says where); an arm driven along one 8 mm into a support would press it that hard,
    so retargeting refuses it in one line, at the edge the check names, and writes nothing. The
    default plan's own check (0.05 mm) passes."""
    data = json.loads(default_plan_file.read_text())
    assert data["command_verified"]["max_penetration"] <= 0.5e-3
    data["command_verified"].update(max_penetration=8.15e-3, max_penetration_at=40.3)
    bad = tmp_path / "plan.json"
    bad.write_text(json.dumps(data))
    out = tmp_path / "traj.csv"
    assert main(["retarget", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "waypoint 40 " in err[0] and "goes 8.15 mm into the supports it was verified against, at its edge 40.30" \
        in err[0] and "not retargeted" in err[0]
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_colliding_placement_names_the_pair(default_plan_file, task, panda):
    from robot.retarget import retarget

    # Supports 1 m thick reach through the robot's hand: the first waypoint collides.
    cfg = replace(panda.config, collision=replace(panda.config.collision, support_thickness=1.0))
    from robot.kinematics import RobotModel

    robot = RobotModel(cfg)
    plan = np.array(json.loads(default_plan_file.read_text())["command"])
    with pytest.raises(RetargetError, match=r"waypoint \d+ .*collision: .*support_"):
        retarget(plan, task, robot)


def test_retarget_rejects_a_bad_plan(tmp_path, capsys):
    bad = tmp_path / "plan.json"
    bad.write_text(json.dumps({"format": "pbd-plan/1", "command": [[0.1, 0.2, 0.0, 0.0], [0.1, "x", 0, 0]]}))
    assert main(["retarget", str(bad), "--out", str(tmp_path / "t.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "command[1]" in err[0]


def test_any_urdf_with_package_dirs_and_srdf(panda, tmp_path):
    """The same arm loaded from its URDF file (+ SRDF) instead of by example-robot-data name."""
    from example_robot_data.robots_loader import getModelPath

    from robot.kinematics import RobotModel

    base = Path(getModelPath("panda_description/urdf/panda.urdf"))
    text = PANDA_TOML.read_text().replace(
        'example_robot_data = "panda"',
        f'urdf = "{base / "panda_description/urdf/panda.urdf"}"\n'
        f'package_dirs = ["{base.parent.parent}"]\n'
        f'srdf = "{base / "panda_description/srdf/panda.srdf"}"')
    cfg_path = tmp_path / "urdf.toml"
    cfg_path.write_text(text)
    robot = RobotModel(load_robot_config(cfg_path))
    assert robot.urdf.endswith("panda.urdf")
    assert len(robot.collision_model.collisionPairs) == len(panda.collision_model.collisionPairs)
    q = np.r_[panda.posture + 0.1, 0.02]
    assert np.allclose(robot.tcp_pose(q).homogeneous, panda.tcp_pose(q).homogeneous)


def test_a_missing_urdf_is_a_config_error(tmp_path):
    from robot.kinematics import RobotModel

    cfg_path = tmp_path / "bad.toml"
    cfg_path.write_text(PANDA_TOML.read_text().replace('example_robot_data = "panda"', 'urdf = "nowhere.urdf"'))
    with pytest.raises(ConfigError, match="nowhere.urdf not found"):
        RobotModel(load_robot_config(cfg_path))
