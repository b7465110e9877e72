"""The seating press: the trajectory ends past the seated pose so that the arm's stiffness
presses the spindle home on a holder mounted off its model.

Physical bounds asserted: the holder's placement opens the contacts as the moved holder's finite
differences say; the linearised seat solves its complementarity problem (gaps and forces
non-negative, never both) and agrees with the quasi-static contact model (the one verification
runs) on the default four-contact seat and the offset-narrow three-contact one; the press leaves
the spindle on its seat with the model's forces, under the jam limit; no offset a random search
finds has a wider margin; on the default holder the pressed motion seats at every corner of the
placement tolerance without jamming, where the unpressed one hangs open a millimetre away; a press
that would jam on the modelled holder is refused; the retargeted trajectory ends where the press
puts it; the config's tolerance is checked.
"""

from __future__ import annotations

import itertools
import json
import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import least_squares

from pbd.errors import ConfigError, PlanFormatError, RetargetError, SeatingError
from pbd.io.trajectory import read_trajectory
from pbd.plan.planner import plan_goal, read_plan
from pbd.plan.seating import SEAT_DRIFT, LinearSeat, Press, Seating, placement_sensitivity, seating_press, with_press
from pbd.sim.quasistatic import QuasiStaticContact
from pbd.task.contacts import ContactCatalogue, parse_formation
from pbd.task.geometry import load_task
from pbd.verify.campaign import grip_of, seating_of
from pbd.verify.holder import placed, seat_floor_centre
from pbd.verify.motions import trajectory_motion
from pbd.verify.trial import TrialRunner, contact_gaps
from robot.config import ComplianceConfig, robot_config_from_dict
from robot.retarget import check_press

ROOT = Path(__file__).resolve().parent.parent
NARROW_GOAL = "body.v0/bottom.e4+head.v2/top.e2+top.v4/head.e1"
#: within micrometres of where the offset-narrow demonstrations end seated (tools/make_variant.py)
NARROW_END = np.array([0.554654, 0.21338091, 0.02904867, 0.00559094])


@pytest.fixture(scope="module")
def plan(default_plan_file):
    return json.loads(default_plan_file.read_text())


@pytest.fixture(scope="module")
def fitted(default_plan_file, task):
    """The default plan's holder fit as a task (its ``holder_geometry``)."""
    from pbd.plan.planner import read_plan

    geometry = read_plan(default_plan_file, task)["geometry"]
    assert geometry is not None
    return geometry


@pytest.fixture(scope="module")
def seating(panda) -> Seating:
    return seating_of(panda.config.compliance)


@pytest.fixture(scope="module")
def narrow():
    """(task, seated q) of the offset-narrow holder on its three contacts, solved exactly."""
    task = load_task(ROOT / "config" / "tasks" / "spindle_offset_narrow.toml")
    contacts = sorted(parse_formation(NARROW_GOAL, task))
    fit = least_squares(lambda x: [float(c.phi(task, np.r_[x, NARROW_END[3]])) for c in contacts], NARROW_END[:3],
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    q = np.r_[fit.x, NARROW_END[3]]
    assert max(abs(float(c.phi(task, q))) for c in contacts) < 1e-9
    return task, q


def _seats(fitted, plan, narrow):
    """(task, formation, seated q) of the default goal and of the offset-narrow one. The
    default's is the plan's end on the holder fit the plan carries (``fitted``), where
    retargeting makes its press (pipeline.retarget): that end is on the fit's seat, which is
    turned a little from the CAD's (1.4 mrad on the default; on the CAD's seat the spindle
    settles by that much under any press)."""
    return [(fitted, plan["goal"], np.asarray(plan["command"][-1], dtype=float)), (narrow[0], NARROW_GOAL, narrow[1])]


def test_a_holder_s_placement_opens_the_contacts_as_the_moved_holder_s_finite_differences_say(task, plan):
    q = np.asarray(plan["command"][-1], dtype=float)
    catalogue = ContactCatalogue(task).contacts
    contacts = [c for c in catalogue if c.type == "VE"][:4] + [c for c in catalogue if c.type == "EV"][:4]
    pivot = seat_floor_centre(task)
    ours = placement_sensitivity(task, contacts, q, pivot)
    h = np.array([1e-6, 1e-6, 1e-5])
    for j in range(3):
        step = np.zeros(3)
        step[j] = h[j]
        fd = [(float(c.phi(placed(task, step), q)) - float(c.phi(placed(task, -step), q))) / (2 * h[j]) for c in contacts]
        assert np.allclose(ours[:, j], fd, atol=1e-7), (j, ours[:, j], fd)


@pytest.mark.parametrize("seed", range(5))
def test_the_linear_seat_solves_its_complementarity_problem(fitted, plan, narrow, seating, seed):
    """Gaps g = W lambda + e, g >= 0, lambda >= 0, g . lambda = 0 (the goal's contacts and the
    head's two stroke stops): for random offsets and placements around either seat."""
    rng = np.random.default_rng(seed)
    for t, formation, q in _seats(fitted, plan, narrow):
        seat = LinearSeat(t, sorted(parse_formation(formation, t)), q, seating)
        offsets = rng.uniform(-1, 1, (40, 3)) * [2e-3, 2e-3, 0.02]
        placements = rng.uniform(-1, 1, (6, 3)) * [1e-3, 1e-3, math.radians(0.5)]
        gaps, forces = seat.solve(offsets, placements)
        assert np.all(np.isfinite(gaps)) and np.all(gaps >= 0) and np.all(forces >= 0)
        assert np.all(np.abs(gaps * forces) < 1e-9)  # [m N]: one or the other
        e = (offsets @ seat.commanded.T)[:, None, :] + (placements @ seat.placing.T)[None] + seat.pushed
        assert np.allclose(gaps, e + forces @ seat.compliance.T, atol=1e-9)
        assert gaps.shape[-1] == seat.m + 2
        # the head's stops: the head never beyond its stroke, the outer stop never pushing it out
        # by more than the spring's preload force
        assert np.all(forces[..., seat.m] <= seating.spring * (seating.preload + t.head.delta_max) + 1e-9)


def test_a_plan_end_a_little_off_its_seat_is_pressed_onto_it_not_along_it(task, plan, seating, panda):
    """The plan is checked to 0.5 mm of its surfaces: its end 0.2 mm above the seat floor still
    gets a press that seats it (the model's spindle on every goal contact, no slide along the seat)."""
    end = np.asarray(plan["command"][-1], dtype=float)
    lifted = end + np.array([0.0, 0.2e-3, 0.0, 0.0])
    press = seating_press(task, plan["goal"], lifted, seating)
    assert press.pressing and press.margin > 0.0
    st = QuasiStaticContact(task, grip_of(panda.config.compliance)).project(lifted, lifted + press.offset)
    contacts = sorted(parse_formation(plan["goal"], task))
    assert contact_gaps(task, contacts, st.q).max() <= seating.seat_gap
    assert abs(st.q[0] - end[0]) < SEAT_DRIFT + 20e-6  # y is the default seat's free direction


def _support_forces(task, contacts, forces) -> dict[str, float]:
    out: dict[str, float] = {}
    for c, f in zip(contacts, forces):
        out[c.support] = out.get(c.support, 0.0) + float(f)
    return out


@pytest.mark.parametrize("which", ["default", "narrow"])
def test_the_press_leaves_the_spindle_on_its_seat_with_the_contact_model_s_forces(fitted, plan, narrow, seating, panda,
                                                                                   which):
    t, formation, q = _seats(fitted, plan, narrow)[which == "narrow"]
    press = seating_press(t, formation, q, seating)
    assert press.pressing and press.margin > 0.0
    assert press.offset[3] == 0.0  # delta is not commanded
    st = QuasiStaticContact(t, grip_of(panda.config.compliance)).project(q, q + press.offset)
    w = t.metric_weights[:3]
    # on the seat: the spring gives what the press commands, to within the drift allowed and the
    # linearisation's second order
    assert np.linalg.norm((st.q - q)[:3] * w) < SEAT_DRIFT + 20e-6
    model = _support_forces(t, st.contacts, st.forces)
    ours = press.support_forces
    assert set(model) == set(ours)
    for support, f in ours.items():
        assert abs(model[support] - f) < 0.05 * f + 0.05, (support, model, ours)
        assert 0.5 < f < seating.force_limit  # it pushes, and under the jam limit


@pytest.mark.parametrize("which", ["default", "narrow"])
def test_no_offset_a_random_search_finds_has_a_wider_margin(fitted, plan, narrow, seating, which):
    t, formation, q = _seats(fitted, plan, narrow)[which == "narrow"]
    press = seating_press(t, formation, q, seating)
    seat = LinearSeat(t, sorted(parse_formation(formation, t)), q, seating)
    tol = np.asarray(seating.tolerance)
    placements = np.array(list(itertools.product(*[(-v, 0.0, v) for v in tol])))
    assert seat.margin(press.offset[None, :3], placements, seating)[0] == pytest.approx(press.margin)
    w = np.asarray(t.metric_weights[:3])
    span = 3.0 * float(np.max(tol * w))
    rng = np.random.default_rng(7)
    trial = rng.uniform(-span, span, (200000, 3)) / w
    on_seat = trial[seat.drift(trial) <= SEAT_DRIFT][:3000]
    assert len(on_seat) > 100
    assert seat.margin(on_seat, placements, seating).max() <= press.margin + 0.05  # [N]


def test_over_the_tolerance_the_pressed_default_motion_seats_at_every_corner_without_jamming(
        task, plan, default_trajectory_file, panda, seating):
    comp = panda.config.compliance
    motion = trajectory_motion(read_trajectory(default_trajectory_file), panda, 100.0)
    for corner in itertools.product(*[(-v, v) for v in seating.tolerance]):
        trial = TrialRunner(placed(task, corner), [plan["goal"]], grip_of(comp), comp.force_limit).run(motion, corner)
        assert trial.seated and not trial.jammed, (corner, trial.jam)
        assert trial.max_force < comp.force_limit


def test_on_a_holder_a_millimetre_away_the_pressed_motion_seats_and_the_unpressed_one_hangs_open(
        task, plan, default_trajectory_file, panda, seating):
    comp = panda.config.compliance
    motion = trajectory_motion(read_trajectory(default_trajectory_file), panda, 100.0)
    contacts = sorted(parse_formation(plan["goal"], task))
    end = np.asarray(plan["command"][-1])
    press = seating_press(task, plan["goal"], end, seating).offset
    # the unpressed motion: the same, its commanded poses no further than the plan's end
    w = task.metric_weights[:3]
    k = int(np.argmin(np.linalg.norm((motion.q[:, :3] - end[:3]) * w, axis=1)))
    unpressed = replace(motion, t=motion.t[:k + 1], q=motion.q[:k + 1], name="unpressed")
    away = press[:2] / np.linalg.norm(press[:2]) * 1e-3  # the holder 1 mm further along the press
    placement = (float(away[0]), float(away[1]), 0.0)
    holder = placed(task, placement)
    runner = TrialRunner(holder, [plan["goal"]], grip_of(comp), comp.force_limit)
    hangs, seats = runner.run(unpressed, placement), runner.run(motion, placement)
    # open beyond the seat rule's gap (0.25 mm): not seated (0.47 mm on the default's plan end)
    assert not hangs.seated and contact_gaps(holder, contacts, hangs.q[-1]).max() > seating.seat_gap
    assert seats.seated and not seats.jammed
    assert seats.max_force < comp.force_limit


def test_a_tolerance_wider_than_the_arm_can_seat_through_is_said_to(task, plan, seating, caplog):
    wide = replace(seating, tolerance=(5e-3, 5e-3, math.radians(3.0)))
    with caplog.at_level("WARNING", logger="pbd.plan.seating"):
        press = seating_press(task, plan["goal"], np.asarray(plan["command"][-1]), wide)
    assert press.margin < 0.0
    assert "cannot seat every contact" in caplog.text and "+-5.00 mm" in caplog.text


def test_no_offset_that_keeps_the_spindle_on_its_seat_is_an_error_not_a_wider_search(task, plan, seating, monkeypatch):
    import pbd.plan.seating as seating_module

    monkeypatch.setattr(seating_module, "SEAT_DRIFT", -1.0)
    with pytest.raises(SeatingError, match="no offset of the 2197 searched keeps the spindle within"):
        seating_press(task, plan["goal"], np.asarray(plan["command"][-1]), seating)


def test_no_formation_free_space_or_no_tolerance_leaves_the_command_as_it_is(task, plan, seating):
    cmd = np.asarray(plan["command"], dtype=float)
    for formation, s in ((None, seating), ("free", seating), (plan["goal"], replace(seating, tolerance=(0.0, 0.0, 0.0)))):
        out, press = with_press(cmd, task, formation, s)
        assert np.array_equal(out, cmd) and len(out) == len(cmd)
        assert not press.pressing and press.support_forces == {}
    out, press = with_press(cmd, task, plan["goal"], seating)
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


def test_a_press_that_would_jam_on_the_modelled_holder_is_refused_at_the_plan_s_end(plan):
    cmd = np.asarray(plan["command"], dtype=float)
    comp = ComplianceConfig(force_limit=10.0)

    def press(forces):
        return Press("g", ("a", "b", "c"), ("bottom", "bottom", "top"), np.array([0.0, -1e-3, 0.0, 0.0]),
                     np.asarray(forces, dtype=float), 0.1)

    check_press(press([4.0, 5.5, 9.0]), comp, cmd)  # 9.5 N and 9 N
    with pytest.raises(RetargetError, match=r"waypoint \d+ .*seating press into g pushes bottom with 10\.5 N.*jam limit 10 N"):
        check_press(press([4.0, 6.5, 1.0]), comp, cmd)


def test_the_retargeted_trajectory_ends_where_the_press_puts_it(task, plan, default_plan_file, default_trajectory_file,
                                                               panda, seating):
    traj = read_trajectory(default_trajectory_file)
    q_end = panda.cspace(traj.positions[-1:])[0][0]
    end = np.asarray(plan["command"][-1])
    fitted = read_plan(default_plan_file, task)["geometry"]
    press = seating_press(fitted, plan["goal"], end, seating)  # on the holder fit the plan carries
    w = task.metric_weights[:3]
    assert np.linalg.norm((q_end[:3] - (end + press.offset)[:3]) * w) < 0.1e-3  # where the press puts it
    assert np.linalg.norm((q_end[:3] - end[:3]) * w) > 0.5e-3  # past the plan's end
    report = json.loads(default_trajectory_file.with_suffix(".json").read_text())["report"]
    assert report["seat_forces"] == pytest.approx(press.support_forces)
    assert report["seat_margin"] == pytest.approx(press.margin)
    assert report["seat_press_offset"] == pytest.approx(press.offset.tolist())


def test_a_placement_tolerance_that_is_negative_or_out_of_range_is_refused():
    raw = tomllib.loads((ROOT / "config" / "robots" / "panda.toml").read_text())
    for key, value in (("seat_placement", -1e-3), ("seat_placement", float("nan")), ("seat_placement", 0.02),
                       ("seat_angle", -0.5), ("seat_angle", 45.0)):
        bad = {**raw, "compliance": {**raw["compliance"], key: value}}
        with pytest.raises(ConfigError, match=key):
            robot_config_from_dict(bad, "panda.toml")
    unsaid = {k: v for k, v in raw["compliance"].items() if k not in ("seat_placement", "seat_angle")}
    quiet = robot_config_from_dict({**raw, "compliance": unsaid}, "panda.toml").compliance
    assert (quiet.seat_placement, quiet.seat_angle) == (0.0, 0.0) and not seating_of(quiet).pressing
    stated = robot_config_from_dict(raw, "panda.toml").compliance
    assert (stated.seat_placement, stated.seat_angle) == (0.001, 0.5)  # the Panda's, stated


def test_the_press_is_made_on_the_holder_fit_the_plan_carries_whatever_the_cad_as_given_says(
        task, plan, fitted, default_plan_file, seating, monkeypatch):
    """A plan carries the holder fit its command was verified against (holder_geometry, read back
    to the bit); the robot side presses into that holder and checks clearance against it, so a
    CAD mounted 2 mm right and 1.5 mm low changes neither, where pressing on that CAD would move
    the press's end by about as much (on the outside variant's seed 3 the CAD's press never seated the spindle on
    the true holder, the fit's seated it)."""
    from pbd import pipeline

    for sp, written in zip(fitted.supports, plan["holder_geometry"]["supports"]):
        assert sp.name == written["name"] and np.array_equal(sp.polygon.vertices, np.array(written["polygon"]))
    moved = placed(task, (2e-3, -1.5e-3, 0.0))  # the CAD as given, mounted that far off
    again = read_plan(default_plan_file, moved)["geometry"]
    assert all(np.array_equal(a.polygon.vertices, b.polygon.vertices) for a, b in zip(fitted.supports, again.supports))
    cmd, goal = read_plan(default_plan_file, task)["command"], plan["goal"]
    on_fit = with_press(cmd, fitted, goal, seating)[0][-1]
    assert np.array_equal(with_press(cmd, again, goal, seating)[0][-1], on_fit)
    on_cad = with_press(cmd, moved, goal, seating)[0][-1]
    assert np.linalg.norm((on_cad - on_fit)[:3] * task.metric_weights[:3]) > 1e-3  # [m]

    seen = {}

    class Seen(Exception):
        pass

    def solve(command, geometry, *args, **kw):
        seen["supports"] = [sp.polygon.vertices for sp in geometry.supports]
        raise Seen

    monkeypatch.setattr("robot.retarget.retarget", solve)
    with pytest.raises(Seen):
        pipeline.retarget(moved, default_plan_file)
    assert all(np.array_equal(a, sp.polygon.vertices) for a, sp in zip(seen["supports"], fitted.supports))


def test_a_plan_whose_holder_geometry_lacks_a_support_of_the_task_is_refused_in_one_line(default_plan_file, task,
                                                                                        tmp_path):
    data = json.loads(default_plan_file.read_text())
    data["holder_geometry"]["supports"] = data["holder_geometry"]["supports"][:1]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(PlanFormatError, match=r"holder_geometry: its supports are \['bottom'\], the task's "
                                              r"\['bottom', 'top'\]"):
        read_plan(tmp_path / "bad.json", task)
    data["holder_geometry"] = {"supports": "none"}
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(PlanFormatError, match="holder_geometry: "):
        read_plan(tmp_path / "bad.json", task)
