"""The seating press: the trajectory ends a little past the seated pose so that the arm's
stiffness presses the spindle home.

Physical bounds asserted: the press closes every goal contact by its depth (finite differences of
the contacts' signed distances, the head free along its axis), it is the least such offset
(scipy's SLSQP as the oracle, on formations pressed straight and at an angle), contacts that
oppose are said to, a press that alone would spring to the jam limit is refused, the retargeted
trajectory ends where the press puts it, and on a holder mounted a millimetre away from the arm
the pressed motion seats where the unpressed one hangs open, its forces under the jam limit.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from pbd.errors import ConfigError, PlanFormatError, RetargetError
from pbd.io.trajectory import read_trajectory
from pbd.plan.planner import plan_goal, read_plan
from pbd.plan.seating import Press, seating_press, with_press
from pbd.task.contacts import PrimitiveContact
from pbd.task.contacts import parse_formation
from pbd.verify.campaign import grip_of
from pbd.verify.trial import TrialRunner, contact_gaps
from pbd.verify.holder import placed
from pbd.verify.motions import trajectory_motion
from robot.config import ComplianceConfig, robot_config_from_dict
from robot.retarget import check_press

ROOT = Path(__file__).resolve().parent.parent
DEPTH = 1.5e-3
#: the default goal (four contacts, pressed straight down) and parts of it that are pressed at an
#: angle (their press turns the spindle: the task metric's weight on theta decides how much)
FORMATIONS = ["goal", "body.v0/bottom.e4", "body.v0/bottom.e4+head.v2/top.e2", "body.v1/bottom.e4+head.v3/top.e2"]


@pytest.fixture(scope="module")
def plan(default_plan_file):
    return json.loads(default_plan_file.read_text())


def _head_delta(task, contacts, q: np.ndarray, offset: np.ndarray) -> float:
    """The head compression that best closes every contact at q + offset, by least squares on
    the contacts' actual signed distances (not their gradients)."""
    from scipy.optimize import least_squares

    base = np.array([c.phi(task, q) for c in contacts])

    def residual(x):
        moved = q + offset + np.array([0.0, 0.0, 0.0, x[0]])
        return np.array([c.phi(task, moved) for c in contacts]) - (base - DEPTH)

    return float(least_squares(residual, [0.0]).x[0])


def _formation(plan, name: str) -> str:
    return plan["goal"] if name == "goal" else name


@pytest.mark.parametrize("name", FORMATIONS)
def test_the_press_closes_every_contact_by_its_depth_with_the_head_free(task, plan, name):
    formation = _formation(plan, name)
    q = np.asarray(plan["command"][-1], dtype=float)
    contacts = sorted(parse_formation(formation, task))
    press = seating_press(task, formation, q, DEPTH)
    assert press.offset[3] == 0.0  # delta is not commanded
    d_delta = _head_delta(task, contacts, q, press.offset)
    moved = q + press.offset + np.array([0.0, 0.0, 0.0, d_delta])
    closed = np.array([c.phi(task, q) - c.phi(task, moved) for c in contacts])
    # to first order: the curvature over 1.5 mm leaves a few micrometres
    assert np.all(np.abs(closed - DEPTH) < 0.05 * DEPTH), closed
    assert press.closed == pytest.approx(np.full(len(contacts), DEPTH), abs=1e-9)
    assert press.achieved == pytest.approx(DEPTH)
    assert np.linalg.norm(press.offset[:2]) < 3 * DEPTH  # a press, not a move


@pytest.mark.parametrize("name", FORMATIONS)
def test_the_press_is_the_least_offset_in_the_task_metric_that_closes_the_contacts(task, plan, name):
    formation = _formation(plan, name)
    q = np.asarray(plan["command"][-1], dtype=float)
    contacts = sorted(parse_formation(formation, task))
    grad = np.array([c.gradient(task, q) for c in contacts])
    w = np.asarray(task.metric_weights, dtype=float)
    ours = seating_press(task, formation, q, DEPTH).offset

    # the oracle, in millimetres and milliradians: (dy, dz, dtheta, d_delta), d_delta free of cost,
    # every contact closed by the depth (to a nanometre: two-sided, since parallel contacts make
    # the equalities redundant)
    depth = 1e3 * DEPTH
    cons = [{"type": "ineq", "fun": lambda x: -(grad @ x) - depth, "jac": lambda x: -grad},
            {"type": "ineq", "fun": lambda x: (grad @ x) + depth + 1e-6, "jac": lambda x: grad}]
    res = minimize(lambda x: float(np.sum((w[:3] * x[:3]) ** 2)), np.zeros(4), method="SLSQP",
                   jac=lambda x: np.r_[2.0 * w[:3] ** 2 * x[:3], 0.0], constraints=cons,
                   options={"ftol": 1e-14, "maxiter": 500})
    assert res.success, res.message
    mine = 1e3 * ours[:3]
    assert np.sum((w[:3] * mine) ** 2) <= np.sum((w[:3] * res.x[:3]) ** 2) * (1 + 1e-6) + 1e-12
    assert np.allclose(mine, res.x[:3], atol=1e-3)  # a micrometre, a microradian


def test_contacts_that_oppose_are_said_to_and_not_claimed_pressed(task, plan, monkeypatch, caplog):
    """Two contacts pushed apart by the same motion: no offset closes both, so the press closes
    neither, says so, and reports nothing achieved."""
    rows = {"body.v0/bottom.e4": np.array([0.0, 1.0, 0.0, 0.0]), "body.v1/bottom.e4": np.array([0.0, -1.0, 0.0, 0.0])}
    monkeypatch.setattr(PrimitiveContact, "gradient", lambda self, task, q: rows[self.label])
    q = np.asarray(plan["command"][-1], dtype=float)
    with caplog.at_level("WARNING", logger="pbd.plan.seating"):
        press = seating_press(task, "body.v0/bottom.e4+body.v1/bottom.e4", q, DEPTH)
    assert "its contacts oppose" in caplog.text
    assert not press.pressing and press.achieved == 0.0


def test_no_formation_free_space_or_no_depth_leaves_the_command_as_it_is(task, plan):
    cmd = np.asarray(plan["command"], dtype=float)
    for formation, depth in ((None, DEPTH), ("free", DEPTH), (plan["goal"], 0.0)):
        out, press = with_press(cmd, task, formation, depth)
        assert np.array_equal(out, cmd) and len(out) == len(cmd)
        assert not press.pressing and press.achieved == 0.0
    out, press = with_press(cmd, task, plan["goal"], DEPTH)
    assert len(out) == len(cmd) + 1 and np.array_equal(out[-1], cmd[-1] + press.offset)


def test_a_plan_ends_in_its_goal_else_in_the_last_state_of_its_sequence(default_plan_file, tmp_path):
    data = read_plan(default_plan_file)
    assert plan_goal(data) == data["goal"]
    old = json.loads(default_plan_file.read_text())
    del old["goal"]
    assert plan_goal(old) == old["sequence"][-1]
    bad = {**json.loads(default_plan_file.read_text()), "goal": 3}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(PlanFormatError, match="'goal' must be a formation's label"):
        read_plan(tmp_path / "bad.json")


def test_a_press_whose_spring_alone_reaches_the_jam_limit_is_refused_at_the_plan_s_end(plan):
    cmd = np.asarray(plan["command"], dtype=float)
    comp = ComplianceConfig(translation=3000.0, force_limit=10.0)
    check_press(Press("g", 1.5e-3, np.array([0.0, -1.5e-3, 0.0, 0.0]), np.array([1.5e-3])), comp, cmd)  # 4.5 N
    with pytest.raises(RetargetError, match=r"waypoint \d+ .*seating press into g .*10\.5 N .*jam limit 10 N"):
        check_press(Press("g", 3.5e-3, np.array([0.0, -3.5e-3, 0.0, 0.0]), np.array([3.5e-3])), comp, cmd)


def test_the_retargeted_trajectory_ends_pressed_past_the_plan_by_the_configured_depth(
        task, plan, default_trajectory_file, panda):
    traj = read_trajectory(default_trajectory_file)
    q_end = panda.cspace(traj.positions[-1:])[0][0]
    press = seating_press(task, plan["goal"], np.asarray(plan["command"][-1]), panda.config.compliance.seat_press)
    target = np.asarray(plan["command"][-1]) + press.offset
    w = task.metric_weights[:3]
    assert np.linalg.norm((q_end[:3] - target[:3]) * w) < 0.1e-3  # where the press puts it
    assert np.linalg.norm((q_end[:3] - np.asarray(plan["command"][-1])[:3]) * w) > 1e-3  # past the plan's end
    meta = json.loads(default_trajectory_file.with_suffix(".json").read_text())
    assert meta["report"]["seat_press"] == pytest.approx(panda.config.compliance.seat_press)
    assert meta["report"]["seat_press_offset"] == pytest.approx(press.offset.tolist())


def test_on_a_holder_a_millimetre_away_the_pressed_motion_seats_and_the_unpressed_one_hangs_open(
        task, plan, default_trajectory_file, panda):
    comp = panda.config.compliance
    motion = trajectory_motion(read_trajectory(default_trajectory_file), panda, 100.0)
    contacts = sorted(parse_formation(plan["goal"], task))
    press = seating_press(task, plan["goal"], np.asarray(plan["command"][-1]), comp.seat_press).offset
    # the unpressed motion: the same, its commanded poses no further than the plan's end
    w = task.metric_weights[:3]
    k = int(np.argmin(np.linalg.norm((motion.q[:, :3] - np.asarray(plan["command"][-1])[:3]) * w, axis=1)))
    unpressed = replace(motion, t=motion.t[:k + 1], q=motion.q[:k + 1], name="unpressed")
    away = press[:3] / np.linalg.norm(press[:2]) * 1e-3  # the holder 1 mm further along the press: the arm is short of it
    placement = (float(away[0]), float(away[1]), 0.0)
    holder = placed(task, placement)
    runner = TrialRunner(holder, [plan["goal"]], grip_of(comp), comp.force_limit)
    hangs, seats = runner.run(unpressed, placement), runner.run(motion, placement)
    assert not hangs.seated and contact_gaps(holder, contacts, hangs.q[-1]).max() > 0.5e-3
    assert seats.seated and not seats.jammed
    assert seats.max_force < comp.force_limit


def test_a_seat_press_that_is_negative_or_would_jam_by_itself_is_refused():
    raw = tomllib.loads((ROOT / "config" / "robots" / "panda.toml").read_text())
    for value in (-1e-3, float("nan"), 0.004):  # 0.004 m x 3000 N/m = 12 N, beyond the 10 N limit
        bad = {**raw, "compliance": {**raw["compliance"], "seat_press": value}}
        with pytest.raises(ConfigError, match="seat_press"):
            robot_config_from_dict(bad, "panda.toml")
    stiff = {**raw, "compliance": {**raw["compliance"], "translation": 20000.0}}
    with pytest.raises(ConfigError, match="set seat_press = 0"):
        robot_config_from_dict(stiff, "panda.toml")
    unsaid = {k: v for k, v in raw["compliance"].items() if k != "seat_press"}
    assert robot_config_from_dict({**raw, "compliance": unsaid}, "panda.toml").compliance.seat_press == 0.0
    assert robot_config_from_dict(raw, "panda.toml").compliance.seat_press == 0.0015  # the Panda's, stated
