"""pbd verify: the arm's motion run closed loop through the quasi-static contact model.

Physical bounds asserted: the default command seats on the true holder with every contact force
under the robot's limit and the spindle within a millimetre of where the arm puts it; a motion
pushed 5 mm into a support jams, one that stops short does not seat; holders placed by a
placement are the same rigid parts (shapely as the oracle); parallel trials equal serial ones.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely import affinity
from shapely.geometry import LineString, Point
from shapely.geometry import Polygon as ShapelyPolygon

from command import main
from pbd import pipeline
from pbd.errors import ConfigError, InputError
from pbd.io.trajectory import read_trajectory, write_trajectory
from pbd.plan.smoothing import smooth_track
from pbd.sim.variants import to_toml
from pbd.task.contacts import parse_formation
from pbd.verify.campaign import Setup, campaign, grip_of, summarise
from pbd.verify.holder import HolderError, parse_holder_error, placed, seat_floor_centre
from pbd.verify.motions import teacher_path, trajectory_motion, via_point_path
from pbd.verify.stage import VerifySettings, goals_of
from pbd.verify.trial import TrialRunner, contact_gaps
from robot.config import robot_config_from_dict

ROOT = Path(__file__).resolve().parent.parent
ONE = VerifySettings(baselines=False)


@pytest.fixture(scope="module")
def demos(task):
    return pipeline.load_demos([pipeline.default_demos_dir()], task)


@pytest.fixture(scope="module")
def default_verification(task, demos, default_trajectory_file):
    return pipeline.verify(task, default_trajectory_file, demos=demos, settings=ONE)


@pytest.fixture(scope="module")
def setup(task, default_plan_file, panda):
    comp = panda.config.compliance
    return Setup(task, goals_of(task, json.loads(default_plan_file.read_text())), grip_of(comp), comp.force_limit)


@pytest.fixture(scope="module")
def command_motion(default_trajectory_file, panda):
    return trajectory_motion(read_trajectory(default_trajectory_file), panda, 100.0)


def test_the_default_command_seats_on_the_true_holder_under_the_force_limit(default_verification, panda, task,
                                                                         default_trajectory_file):
    v = default_verification
    assert v.geometry.startswith("the true holder")
    s = v.command
    assert (s.trials, s.seated, s.jammed) == (1, 1, 0)
    trial = v.trials["command"][0]
    assert 0.5 < trial.max_force < panda.config.compliance.force_limit  # it touches, and gently
    assert 0.0 < trial.time_to_seat <= s.duration
    # the supports stop the spindle where the plan ends: short of where the arm presses it by
    # about the press (the spring's give)
    press = np.asarray(read_trajectory(default_trajectory_file).meta["report"]["seat_press_offset"][:3])
    assert trial.final_error == pytest.approx(float(np.linalg.norm(press * task.metric_weights[:3])), abs=0.3e-3)


def test_a_motion_pushed_5_mm_into_the_bottom_support_jams(setup, command_motion):
    pushed = replace(command_motion, q=command_motion.q - np.array([0.0, 0.005, 0.0, 0.0]), name="pushed")
    trial = TrialRunner(setup.task, list(setup.goals), setup.grip, setup.force_limit).run(pushed)
    assert trial.jammed and not trial.seated and "beyond the limit" in trial.jam
    assert trial.max_force > setup.force_limit
    assert trial.t[-1] < pushed.duration  # the collision reflex stopped it


def test_a_motion_that_stops_short_does_not_seat(setup, command_motion):
    k = int(0.9 * len(command_motion.t))
    short = replace(command_motion, t=command_motion.t[:k], q=command_motion.q[:k], name="short")
    trial = TrialRunner(setup.task, list(setup.goals), setup.grip, setup.force_limit).run(short)
    assert not trial.seated and not trial.jammed and trial.time_to_seat is None


def test_trials_in_parallel_give_what_trials_one_after_another_give(setup, command_motion):
    error = HolderError(1e-3, np.radians(0.5))
    _, serial = campaign(setup, [command_motion], error, 3, seed=4, jobs=1)
    _, parallel = campaign(setup, [command_motion], error, 3, seed=4, jobs=2)
    for a, b in zip(serial["command"], parallel["command"]):
        assert (a.placement, a.seated, a.jammed, a.time_to_seat) == (b.placement, b.seated, b.jammed, b.time_to_seat)
        assert a.peak_force == pytest.approx(b.peak_force, abs=1e-9)
    assert summarise(command_motion, serial["command"]).trials == 3


def test_placement_draws_are_seeded_and_within_their_bounds():
    err = HolderError(1e-3, np.radians(0.5))
    a, b = err.draw(200, 7), err.draw(200, 7)
    assert np.array_equal(a, b) and not np.array_equal(a, err.draw(200, 8))
    assert np.all(np.abs(a[:, :2]) <= 1e-3) and np.all(np.abs(a[:, 2]) <= np.radians(0.5))
    g = HolderError(1e-3, np.radians(0.5), "gaussian").draw(4000, 1)
    assert np.std(g[:, 0]) == pytest.approx(1e-3, rel=0.1)


@settings(max_examples=25, deadline=None)
@given(st.floats(-3e-3, 3e-3), st.floats(-3e-3, 3e-3), st.floats(-0.05, 0.05))
def test_a_placed_holder_is_the_same_rigid_supports_turned_about_the_seat_and_moved(task, dy, dz, angle):
    moved = placed(task, (dy, dz, angle))
    pivot = seat_floor_centre(task)
    for before, after in zip(task.supports, moved.supports):
        oracle = affinity.translate(affinity.rotate(ShapelyPolygon(before.polygon.vertices), angle, origin=tuple(pivot),
                                                    use_radians=True), dy, dz)
        got = ShapelyPolygon(after.polygon.vertices)
        assert got.symmetric_difference(oracle).area < 1e-12
        assert got.area == pytest.approx(ShapelyPolygon(before.polygon.vertices).area, rel=1e-12)
        origin = affinity.translate(affinity.rotate(Point(before.sensor_origin), angle, origin=tuple(pivot),
                                                    use_radians=True), dy, dz)
        assert Point(after.sensor_origin).distance(origin) < 1e-12
    assert moved.body is task.body and moved.head is task.head


@settings(max_examples=25, deadline=None)
@given(st.floats(0.50, 0.56), st.floats(0.20, 0.26), st.floats(-0.3, 0.3), st.floats(0.0, 0.02))
def test_a_contact_gap_is_the_distance_from_the_vertex_to_the_edge_segment(task, y, z, theta, delta):
    q = np.array([y, z, theta, delta])
    goal = sorted(parse_formation("body.v0/bottom.e4+head.v2/top.e2+top.v1/head.e2", task))
    gaps = contact_gaps(task, goal, q)
    for c, gap in zip(goal, gaps):
        sup = task.support(c.support).polygon.vertices
        if c.type == "VE":
            point, edge = task.part_vertices(q, c.part)[c.vertex], sup[[c.edge, (c.edge + 1) % len(sup)]]
        else:
            poly = task.part_vertices(q, c.part)
            point, edge = sup[c.vertex], poly[[c.edge, (c.edge + 1) % len(poly)]]
        assert gap == pytest.approx(Point(point).distance(LineString(edge)), abs=1e-12)


def test_the_baselines_are_the_median_teacher_and_the_line_through_the_via_points(task, demos, default_plan_file):
    plan = json.loads(default_plan_file.read_text())
    path, name = teacher_path(task, demos)
    smoothed = {d.name: task.path_length(smooth_track(d.q, keep_ends=False)) for d in demos}
    shorter = sum(v < smoothed[name] for v in smoothed.values())
    assert shorter == (len(demos) - 1) // 2  # the (lower) median
    raw = task.path_length(next(d for d in demos if d.name == name).q)
    assert 0.2 * raw < task.path_length(path) < raw  # the tracker noise smoothed out, the motion kept
    via = via_point_path(plan)
    assert len(via) == len(plan["sequence"]) + 1
    assert np.allclose(via[0], plan["command"][0]) and np.allclose(via[-1], plan["command"][-1])
    assert task.path_length(via) <= task.path_length(np.asarray(plan["command"])) + 1e-12  # chords are shortest
    with pytest.raises(InputError, match="command_via_points"):
        via_point_path({k: v for k, v in plan.items() if k != "command_via_points"})


def test_a_holder_error_is_read_as_millimetres_and_degrees_or_refused_in_one_line():
    err = parse_holder_error("1,0.5")
    assert err.position == pytest.approx(1e-3) and err.angle == pytest.approx(np.radians(0.5))
    for bad in ("1", "1,x", "-1,0.5", "nan,1"):
        with pytest.raises(InputError):
            parse_holder_error(bad)


def test_a_compliance_that_is_not_a_positive_finite_stiffness_is_refused(tmp_path):
    raw = tomllib.loads((ROOT / "config" / "robots" / "panda.toml").read_text())
    for key, value in (("translation", 0.0), ("rotation", -1.0), ("force_limit", float("inf"))):
        bad = {**raw, "compliance": {**raw["compliance"], key: value}}
        with pytest.raises(ConfigError, match=f"compliance.*{key}|{key}.*compliance"):
            robot_config_from_dict(bad, "panda.toml")


def _robot_pushed_down(tmp_path: Path, dz: float) -> Path:
    """The Panda's config with the task frame dz [m] higher: the same joints put the spindle dz
    lower against the holder."""
    raw = tomllib.loads((ROOT / "config" / "robots" / "panda.toml").read_text())
    raw["placement"]["task_frame"][2][3] += dz
    raw["robot"]["example_robot_data"] = raw["robot"].get("example_robot_data", "panda")
    path = tmp_path / "panda_pushed.toml"
    path.write_text(to_toml(raw))
    return path


def test_pbd_verify_exits_0_when_the_command_seats_and_1_when_it_jams_or_stops_short(
        tmp_path, default_trajectory_file, capsys):
    demos = str(pipeline.default_demos_dir())
    traj = str(default_trajectory_file)
    assert main(["verify", traj, "--demos", demos, "--no-baselines", "--out", str(tmp_path / "v.json")]) == 0
    out = capsys.readouterr().out
    assert "command: seated 1 of 1" in out and json.loads((tmp_path / "v.json").read_text())["format"] == "pbd-verify/1"
    pushed = _robot_pushed_down(tmp_path, 0.005)
    assert main(["verify", traj, "--demos", demos, "--no-baselines", "--robot", str(pushed)]) == 1
    assert "jammed 1" in capsys.readouterr().out
    t = read_trajectory(default_trajectory_file)
    k = int(0.9 * len(t.t))
    short = replace(t, t=t.t[:k], positions=t.positions[:k], velocities=t.velocities[:k])
    write_trajectory(short, tmp_path / "short.csv")
    assert main(["verify", str(tmp_path / "short.csv"), "--demos", demos, "--no-baselines"]) == 1
    assert "seated 0 of 1" in capsys.readouterr().out


@pytest.mark.parametrize("args, what", [(["--trials", "0"], "--trials"), (["--holder-error", "1mm"], "--holder-error"),
                                        (["--rate", "-5"], "--rate"), (["--min-success", "2"], "--min-success")])
def test_pbd_verify_refuses_bad_options_in_one_line_with_exit_code_2(default_trajectory_file, capsys, args, what):
    assert main(["verify", str(default_trajectory_file), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pbd verify: ") and what in err[0]


def test_the_measured_joints_of_a_virtual_execution_seat_the_spindle_too(task, demos, default_trajectory_file, tmp_path):
    pipeline.execute(default_trajectory_file, log=tmp_path / "log", progress=pipeline.QUIET)
    v = pipeline.verify(task, default_trajectory_file, demos=demos, log=tmp_path / "log", settings=ONE)
    s = v.summaries["measured"]
    assert (s.trials, s.seated, s.jammed) == (1, 1, 0) and s.force_max < 10.0
    with pytest.raises(InputError, match="joints.csv"):
        pipeline.verify(task, default_trajectory_file, demos=demos, log=tmp_path / "nowhere", settings=ONE)


def test_without_the_truth_the_model_holder_fit_is_verified_with_its_uncertainty_as_the_placement_error(
        task, default_trajectory_file, default_plan_file):
    model = default_plan_file.parent / "model.json"
    v = pipeline.verify(task, default_trajectory_file, model=model, settings=replace(ONE, trials=2))
    sd = json.loads(model.read_text())["holder"]["placement_sd"]
    assert v.geometry.startswith("the model's holder fit") and v.error.distribution == "gaussian"
    assert v.error.position == pytest.approx(max(sd["y"], sd["z"])) and v.error.angle == pytest.approx(sd["angle_rad"])
    about = json.loads(model.read_text())["holder"]["about"]
    assert v.error.pivot == pytest.approx(tuple(about))  # the fit's placement is about its own reference point
    assert v.command.trials == 2 and v.placements.shape == (2, 3)


def test_free_space_left_unprojected_gives_what_the_projection_gives(setup, command_motion):
    runner = TrialRunner(setup.task, list(setup.goals), setup.grip, setup.force_limit)
    fast = runner.run(command_motion)
    every = np.full(len(command_motion.t), -1.0)  # no clearance anywhere: every sample projected
    runner._room = lambda motion: every
    slow = runner.run(command_motion)
    assert np.abs(fast.q - slow.q).max() < 1e-9 and np.abs(fast.force - slow.force).max() < 1e-6
    assert (fast.seated, fast.time_to_seat) == (slow.seated, slow.time_to_seat)


def _log(tmp_path: Path, text: bytes) -> Path:
    (tmp_path / "log").mkdir()
    (tmp_path / "log" / "joints.csv").write_bytes(text)
    return tmp_path / "log"


@pytest.mark.parametrize("body, why", [(b"\n0.004,0\n0.004,0\n", "t does not increase"), (b"\xff\xfe\n", "UTF-8"),
                                       (b"\n0.004,x\n0.008,0\n", "not a number")])
def test_a_bad_execution_log_is_one_input_error_naming_the_file(task, panda, tmp_path, body, why):
    from pbd.verify.motions import log_motion

    header = ",".join(["t"] + [f"{j}.meas" for j in panda.joints]).encode()
    cols = len(panda.joints)
    rows = body if why == "UTF-8" else header + b"\n" + b"".join(
        line + b",0" * (cols - 1) + b"\n" for line in body.strip().split(b"\n"))
    with pytest.raises(InputError, match=f"joints.csv.*{why}"):
        log_motion(_log(tmp_path, rows), panda, 100.0)


def test_via_points_that_are_not_four_finite_numbers_are_refused():
    for bad in ([[0, 0, 0, 0], [1, 2, 3]], [[0, 0, 0, 0], ["a", 0, 0, 0]], [[0, 0, 0, 0], [float("nan"), 0, 0, 0]]):
        with pytest.raises(InputError, match="four finite numbers"):
            via_point_path({"command_via_points": bad})


def test_a_robot_config_that_is_not_there_is_refused_not_replaced(default_trajectory_file, tmp_path, capsys):
    assert main(["verify", str(default_trajectory_file), "--robot", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.toml" in err[0] and "not found" in err[0]
