"""``pbd verify`` as one stage: a trajectory (or its execution log) against the holder, with the
baselines, the placement-error campaign, the success curve, and the file they go into.

Which holder is trusted: the true one where it is known (simulated recordings carry it in their
sidecars, :func:`truth_of`); else the model's holder fit with its placement uncertainty (one
sigma) as a Gaussian placement error when none is given; else the task file's CAD. The goal
formations: the plan's goal (the trajectory's source plan), else the task file's assembled
formation.

Output ``verify.json`` (``pbd-verify/1``): the settings, every trial's outcome, each motion's
summary, the force trace of the command's first trial, and the curve if asked for. Units: m,
rad, s, N.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pbd.errors import InputError, RetargetError
from pbd.verify.campaign import Setup, Summary, campaign, grip_of, success_curve, summarise
from pbd.verify.holder import HolderError
from pbd.verify.motions import log_motion, retargeted_motion, teacher_path, trajectory_motion, via_point_path
from pbd.verify.trial import Motion, SeatRule, Trial

log = logging.getLogger(__name__)

FORMAT = "pbd-verify/1"
#: the run report's curve: placement error from 0 to 3 mm and 1.5 degrees
CURVE_FULL = HolderError(3e-3, float(np.radians(1.5)))


@dataclass(frozen=True)
class VerifySettings:
    """trials: trials per motion; error: the placement error (None: the trusted holder only, or
    the model's uncertainty); seed: of the placement draws; rate_hz: the verification's sample
    rate [Hz]; jobs: parallel processes; baselines: also verify the two baselines;
    curve_levels / curve_trials: the success curve (0 levels: none); rule: SeatRule."""

    trials: int = 1
    error: HolderError | None = None
    seed: int = 0
    rate_hz: float = 100.0
    jobs: int = 1
    baselines: bool = True
    curve_levels: int = 0
    curve_trials: int = 10
    rule: SeatRule = SeatRule()


@dataclass
class Verification:
    """What a verification gave: the holder trusted (in words), the goals, the placement error
    used, each motion's summary and trials, the placements, the curve rows, and why a baseline
    was left out."""

    geometry: str
    goals: tuple[str, ...]
    error: HolderError | None
    summaries: dict[str, Summary]
    trials: dict[str, list[Trial]]
    placements: np.ndarray
    curve: list[dict] = field(default_factory=list)
    left_out: dict[str, str] = field(default_factory=dict)
    compliance: str = ""

    @property
    def command(self) -> Summary:
        return self.summaries["command"] if "command" in self.summaries else self.summaries["measured"]

    def lines(self) -> list[str]:
        err = self.error.describe() if self.error is not None else "none (the holder as trusted)"
        out = [f"holder: {self.geometry}; placement error {err}; goal {' or '.join(self.goals)}",
               f"compliance: {self.compliance}"]
        out += [s.line() for s in self.summaries.values()]
        out += [f"{name}: left out ({why})" for name, why in self.left_out.items()]
        return out


def truth_of(task, demos):
    """The true holder of simulated recordings (their sidecars' truth geometry), else None."""
    from pbd.learn.evaluation import truth_task

    for d in demos or ():
        geo = truth_task(task, d)
        if geo is not None:
            return geo
    return None


def trusted_holder(task, truth=None, model=None, carried=None) -> tuple[object, str, HolderError | None]:
    """(the geometry verified against, what it is in words, the placement error it implies): the
    truth, else the model's holder fit with its uncertainty, else the holder fit the plan
    carries (``carried``: what its command was verified against and its trajectory pressed
    into), else the task's CAD."""
    if truth is not None:
        return truth, "the true holder (the recordings' sidecars)", None
    if model is not None and model.holder is not None:
        # the fit's one-sigma placement, about its own reference point; the larger of the y and z
        # sigmas for both, their correlations left out
        sd, about = model.holder["placement_sd"], model.holder["about"]
        err = HolderError(float(max(sd["y"], sd["z"])), float(sd["angle_rad"]), "gaussian",
                          (float(about[0]), float(about[1])))
        return model.geometry(task), "the model's holder fit, its uncertainty as the placement error", err
    if carried is not None:
        return carried, "the holder fit the plan carries (its uncertainty comes with --model)", None
    return task, "the task file's CAD", None


def goals_of(task, plan: dict | None) -> tuple[str, ...]:
    """The goal formations: the formation the plan ends in (pbd.plan.planner.plan_goal, the one
    its trajectory is pressed into), else the task file's assembled formation."""
    from pbd.plan.planner import plan_goal
    from pbd.task.contacts import assembled_formation, formation_label

    goal = plan_goal(plan) if plan is not None else None
    return (str(goal),) if goal else (formation_label(assembled_formation(task)),)


def baseline_motions(task, robot, plan: dict | None, demos, rate_hz: float,
                     pressed_on=None) -> tuple[list[Motion], dict[str, str]]:
    """The two baselines' motions (retargeted and pressed into the goal as the command is: on
    ``pressed_on``, the plan's holder fit, else the task's CAD), and why one was left out
    (name -> reason)."""
    out, left = [], {}
    paths = {}
    if demos:
        paths["teacher"] = teacher_path(task, demos)[0]
    else:
        left["teacher"] = "no demonstrations given"
    try:
        if plan is None:
            raise InputError("no plan (none given, and the trajectory's source plan is not found)")
        paths["via_points"] = via_point_path(plan)
    except InputError as exc:
        left["via_points"] = str(exc)
    goal = goals_of(task, plan)[0]
    for name, path in paths.items():
        try:
            out.append(retargeted_motion(name, path, pressed_on or task, robot, rate_hz, goal)[0])
        except RetargetError as exc:
            left[name] = f"not retargeted: {exc}"
    return out, left


def verify_trajectory(task, traj, robot, plan: dict | None = None, demos=None, truth=None, model=None,
                      log_dir: str | Path | None = None, settings: VerifySettings = VerifySettings()) -> Verification:
    """Verify a trajectory (or, with log_dir, its measured execution) and the baselines."""
    carried = (plan or {}).get("geometry")  # read_plan with the task: the plan's holder fit
    geometry, where, implied = trusted_holder(task, truth, model, carried)
    error = settings.error or implied
    motion = log_motion(log_dir, robot, settings.rate_hz) if log_dir else trajectory_motion(traj, robot, settings.rate_hz)
    motions, left = [motion], {}
    if settings.baselines:
        extra, left = baseline_motions(task, robot, plan, demos, settings.rate_hz, carried)
        motions += extra
    comp = robot.config.compliance
    setup = Setup(geometry, goals_of(task, plan), grip_of(comp), comp.force_limit, settings.rule,
                  error.pivot if error is not None else None)
    trials = settings.trials if error is not None else 1
    placements, done = campaign(setup, motions, error, trials, settings.seed, settings.jobs)
    full = replace(CURVE_FULL, distribution=error.distribution) if error is not None else CURVE_FULL
    curve = (success_curve(setup, motions, full, settings.curve_levels, settings.curve_trials,
                           settings.seed, settings.jobs) if settings.curve_levels else [])
    return Verification(where, setup.goals, error, {m.name: summarise(m, done[m.name]) for m in motions}, done,
                        placements, curve, left, comp.source)


def verification_dict(v: Verification, trajectory: str, seed: int) -> dict:
    """The verification as pbd-verify/1 data."""
    trace = v.trials[v.command.motion][0]
    err = None if v.error is None else {"position": v.error.position, "angle": v.error.angle,
                                        "distribution": v.error.distribution, "seed": seed}
    return {
        "format": FORMAT, "trajectory": trajectory, "geometry": v.geometry, "goals": list(v.goals),
        "compliance": v.compliance, "holder_error": err, "placements": v.placements.tolist(),
        "summaries": [s.to_dict() for s in v.summaries.values()],
        "trials": {name: [{"placement": list(t.placement), "seated": t.seated, "time_to_seat": t.time_to_seat,
                           "jammed": t.jammed, "jam": t.jam, "peak_force": t.peak_force,
                           "final_error": t.final_error} for t in ts] for name, ts in v.trials.items()},
        "trace": {"motion": trace.motion, "placement": list(trace.placement), "t": trace.t.tolist(),
                  "force": {s: trace.force[:, i].tolist() for i, s in enumerate(trace.peak_force)}},
        "curve": v.curve, "left_out": v.left_out,
    }


def write_verification(v: Verification, path: str | Path, trajectory: str, seed: int) -> Path:
    """Write verify.json atomically."""
    from pbd.io.atomic import write_text

    return write_text(path, json.dumps(verification_dict(v, trajectory, seed), indent=1, allow_nan=False) + "\n")
