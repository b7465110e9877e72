"""Benchmark: closed-loop verification in simulation (pbd.verify) of the default trajectory: the
embedded demonstrations fitted and denoised (as `pbd run` does) and retargeted onto the
embedded Panda, verified against the task file's CAD holder.

Prints the machine (platform, os.cpu_count), then:

- cold: one trial as a user waits for it, a fresh `python -c` process running the whole
  pbd.pipeline.verify (baselines off, one trial at the holder as trusted): wall time [s] with
  interpreter start-up and imports, median of --repeat;
- warm: one trial in this process (pbd.verify.trial.TrialRunner.run of the command's motion,
  the model built once, a first run untimed), median of --repeat [s];
- parallel: --trials N placements drawn uniform within 1 mm in y and z and 0.5 deg
  (pbd.verify.holder.HolderError), run in --jobs processes (pbd.verify.campaign.run_trials):
  wall time [s] and seconds per trial, against the warm trial.

    python tools/bench_verify.py [--repeat 3] [--trials 20] [--jobs 2]

Other work on the machine skews wall times: repeat and take medians.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_retarget import default_plan

#: the parallel trials' placement error: 1 mm in y and z, 0.5 deg
POSITION_ERROR, ANGLE_ERROR = 1e-3, float(np.radians(0.5))

COLD = """
from pbd import pipeline
from pbd.verify.stage import VerifySettings
pipeline.verify(pipeline.load_task(), {trajectory!r}, plan={plan!r}, settings=VerifySettings(baselines=False))
"""


def machine() -> str:
    return (f"machine: {platform.platform()}, {platform.machine()}, {os.cpu_count()} CPUs (os.cpu_count), "
            f"Python {platform.python_version()}")


def default_trajectory(out: Path) -> tuple[Path, Path]:
    """The default plan (bench_retarget.default_plan) retargeted onto the embedded Panda:
    (out/trajectory.csv, out/plan.json)."""
    from pbd import pipeline

    plan = default_plan(out)
    pipeline.retarget(pipeline.load_task(), plan, out=out / "trajectory.csv")
    return out / "trajectory.csv", plan


def cold(trajectory: Path, plan: Path, repeat: int) -> list[float]:
    """Wall times [s] of pbd.pipeline.verify in a fresh interpreter each run."""
    code = COLD.format(trajectory=str(trajectory), plan=str(plan))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return times


def setup_and_motion(trajectory: Path, plan: Path):
    """The verification's shared setup (the CAD holder, the plan's goal, the Panda's compliance)
    and the command's motion at 100 Hz, as pbd.verify.stage.verify_trajectory makes them."""
    from pbd import pipeline
    from pbd.io.trajectory import read_trajectory
    from pbd.plan.planner import read_plan
    from pbd.verify.campaign import Setup, grip_of
    from pbd.verify.motions import trajectory_motion
    from pbd.verify.stage import goals_of
    from robot.config import load_default_robot
    from robot.kinematics import RobotModel

    task, robot = pipeline.load_task(), RobotModel(load_default_robot())
    comp = robot.config.compliance
    setup = Setup(task, goals_of(task, read_plan(plan)), grip_of(comp), comp.force_limit)
    return setup, trajectory_motion(read_trajectory(trajectory), robot, 100.0)


def warm(setup, motion, repeat: int) -> list[float]:
    """Times [s] of one TrialRunner.run in this process (the first run untimed)."""
    from pbd.verify.trial import TrialRunner

    runner = TrialRunner(setup.task, list(setup.goals), setup.grip, setup.force_limit, setup.rule)
    times = []
    for i in range(repeat + 1):
        t0 = time.perf_counter()
        runner.run(motion)
        if i:
            times.append(time.perf_counter() - t0)
    return times


def parallel(setup, motion, trials: int, jobs: int) -> tuple[float, int]:
    """Wall time [s] of ``trials`` placements in ``jobs`` processes, and how many seated."""
    from pbd.verify.campaign import run_trials
    from pbd.verify.holder import HolderError

    placements = HolderError(POSITION_ERROR, ANGLE_ERROR).draw(trials, 0)
    t0 = time.perf_counter()
    done = run_trials(setup, [motion], placements, jobs)[motion.name]
    return time.perf_counter() - t0, sum(t.seated for t in done)


def spread(times: list[float]) -> str:
    return (f"median {statistics.median(times):.3f} s (min {min(times):.3f}, max {max(times):.3f}, "
            f"{len(times)} runs)")


def run(repeat: int, trials: int, jobs: int) -> None:
    logging.disable(logging.WARNING)
    print(machine(), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        trajectory, plan = default_trajectory(Path(tmp))
        setup, motion = setup_and_motion(trajectory, plan)
        print(f"default trajectory: {motion.duration:.2f} s, {len(motion.t)} samples at 100 Hz", flush=True)
        print(f"cold pbd.pipeline.verify, one trial (fresh process, imports included): "
              f"{spread(cold(trajectory, plan, repeat))}", flush=True)
        one = warm(setup, motion, repeat)
        print(f"warm one trial (TrialRunner.run): {spread(one)}", flush=True)
        wall, seated = parallel(setup, motion, trials, jobs)
    print(f"{trials} trials within +-{1e3 * POSITION_ERROR:g} mm / +-{np.degrees(ANGLE_ERROR):g} deg in {jobs} "
          f"processes: {wall:.2f} s, {wall / trials:.3f} s per trial, "
          f"{statistics.median(one) / (wall / trials):.2f} x as fast as warm trials one after another (process "
          f"start-up included); {seated} of {trials} seated", flush=True)


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--trials", type=int, default=20, help="placements of the parallel run")
    p.add_argument("--jobs", type=int, default=min(4, os.cpu_count() or 1), help="processes of the parallel run")
    a = p.parse_args()
    run(a.repeat, a.trials, a.jobs)
