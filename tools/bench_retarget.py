"""Benchmark: retargeting the embedded default plan.

Prints: IK of a 2,000-waypoint path (requirement <= 0.5 s), time-parameterisation of that path
(<= 1 s), and the trajectory's duration against a toppra time-optimal parameterisation of the
same joint path under the same velocity and acceleration limits (and the same contact speed
caps) in the same run (requirement <= 1.25 x). toppra is a benchmark-only dependency:

    pip install toppra && python tools/bench_retarget.py [--plan plan.json] [--repeat 3] [--robot ROBOT.toml]

--robot measures another arm (e.g. config/robots/ur5.toml; default: the embedded Panda).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def default_plan(out: Path) -> Path:
    """Fit and denoise the embedded demonstrations (as `pbd run` does) into out/plan.json."""
    from pbd import pipeline

    task = pipeline.load_task()
    demos = pipeline.load_demos([pipeline.default_demos_dir()], task)
    pipeline.fit(task, demos, out=out / "model.json")
    pipeline.denoise(task, demos, out / "model.json", out / "plan.json")
    return out / "plan.json"


def toppra_duration(s, Q, limits, cap) -> float:
    import toppra
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    path = toppra.SplineInterpolator(s, Q)
    d1 = path(s, 1)
    vmax = np.broadcast_to(limits.velocity, Q.shape).copy()
    with np.errstate(invalid="ignore"):
        folded = np.where(np.isfinite(cap)[:, None], np.abs(d1) * cap[:, None], np.inf)
    # The path-speed cap sdot <= cap(s) folded into joint velocity limits |q'_i| sdot <= |q'_i| cap.
    vmax = np.maximum(np.minimum(vmax, folded), 1e-9)

    def vlim(ss):
        v = np.array([np.interp(ss, s, vmax[:, k]) for k in range(Q.shape[1])]).T
        return np.stack([-v, v], axis=-1)

    pc_vel = constraint.JointVelocityConstraintVarying(vlim)
    pc_acc = constraint.JointAccelerationConstraint(np.stack([-limits.acceleration, limits.acceleration], axis=1))
    inst = algo.TOPPRA([pc_vel, pc_acc], path, gridpoints=s, parametrizer="ParametrizeConstAccel")
    traj = inst.compute_trajectory(0.0, 0.0)
    if traj is None:
        raise RuntimeError("toppra found no parameterisation")
    return float(traj.duration)


def run(plan_path: Path | None, repeat: int, robot_path: Path | None = None) -> None:
    logging.disable(logging.WARNING)
    from pbd.plan.planner import plan_goal, read_plan
    from pbd.plan.seating import with_press
    from pbd.verify.campaign import seating_of
    from pbd.task.geometry import load_default_task
    from robot.config import load_default_robot, load_robot_config
    from robot.kinematics import RobotModel
    from robot.retarget import smooth_path, solve_waypoints, speed_caps, tcp_speed_check
    from robot.timing import JointLimits, JointPath, time_parameterise

    task = load_default_task()
    with tempfile.TemporaryDirectory() as tmp:
        plan = read_plan(plan_path or default_plan(Path(tmp)))
    robot = RobotModel(load_robot_config(robot_path) if robot_path else load_default_robot())
    cfg = robot.config
    print(f"robot: {cfg.model.name} ({cfg.source})")
    w = task.metric_weights
    # what pbd retarget follows: the plan's command and its seating press into the plan's goal
    command = with_press(plan["command"], task, plan_goal(plan), seating_of(cfg.compliance))[0]
    _, s = smooth_path(command, cfg.ik.path_tolerance, cfg.ik.waypoint_spacing, w)
    # The same smoothing, with the spacing that gives 2,000 waypoints.
    waypoints, s = smooth_path(command, cfg.ik.path_tolerance, s[-1] / 1999, w)
    print(f"path: {len(waypoints)} waypoints over {1e3 * s[-1]:.1f} mm (C-space metric)")
    ik_times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        Q, fig = solve_waypoints(robot, waypoints)
        ik_times.append(time.perf_counter() - t0)
    print(f"IK of {len(waypoints)} waypoints: median {statistics.median(ik_times):.3f} s "
          f"({1e6 * statistics.median(ik_times) / len(waypoints):.0f} us per waypoint), worst error "
          f"{1e3 * fig['position_error']:.2e} mm / {np.degrees(fig['angle_error']):.2e} deg")
    cap, contact = speed_caps(robot, task, waypoints, s, False)
    check = tcp_speed_check(robot, task, s, contact, False)
    limits = JointLimits(robot.velocity, robot.acceleration, robot.jerk)
    path = JointPath(s, Q)
    tp_times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        timed = time_parameterise(path, limits, cap, cfg.timing.rate_hz, cfg.timing.acceleration_margin,
                                  cfg.timing.knot_interval, check=check)
        tp_times.append(time.perf_counter() - t0)
    print(f"time-parameterisation (TOPP + Ruckig knots, {len(timed.t)} samples): median "
          f"{statistics.median(tp_times):.3f} s, {timed.rounds} lowering rounds")
    t0 = time.perf_counter()
    ref = toppra_duration(s, Q, limits, cap)
    t_toppra = time.perf_counter() - t0
    print(f"duration {timed.duration:.3f} s vs toppra (velocity + acceleration limits, same caps) {ref:.3f} s "
          f"(toppra took {t_toppra:.2f} s): ratio {timed.duration / ref:.3f} (requirement <= 1.25)")
    compare_written(robot, task, command)


def compare_written(robot, task, command) -> None:
    """The trajectory pbd retarget writes (the config's own waypoint spacing; command: the plan's
    command already pressed into its goal) against toppra on the same joint path and caps."""
    from robot.retarget import retarget, smooth_path, speed_caps
    from robot.timing import JointLimits

    cfg = robot.config
    res = retarget(command, task, robot)
    _, s = smooth_path(command, cfg.ik.path_tolerance, cfg.ik.waypoint_spacing, task.metric_weights)
    cap, _ = speed_caps(robot, task, res.waypoints, s, False)
    ref = toppra_duration(s, res.Q, JointLimits(robot.velocity, robot.acceleration, robot.jerk), cap)
    print(f"written trajectory ({len(res.waypoints)} waypoints): duration {res.report.duration:.3f} s vs toppra "
          f"{ref:.3f} s: ratio {res.report.duration / ref:.3f} (requirement <= 1.25)")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--plan", type=Path, help="a pbd-plan/1 file (default: fit and denoise the embedded demonstrations)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--robot", type=Path, help="a robot TOML (default: the embedded config/robots/panda.toml)")
    a = p.parse_args()
    run(a.plan, a.repeat, a.robot)
