"""Shared fixtures: the reference task geometry and a second, offset one.

Files are located relative to the repository root (this file's parent's parent), so the
tests do not depend on the working directory.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from pbd.task.geometry import TaskGeometry, load_task

ROOT = Path(__file__).resolve().parent.parent
TASK_DIR = ROOT / "config" / "tasks"
REFERENCE_TASK_FILE = TASK_DIR / "spindle.toml"
OFFSET_TASK_FILE = TASK_DIR / "spindle_offset.toml"


def load_raw(path: Path) -> dict:
    """The task file as plain TOML data (for oracles that must not go through the loader)."""
    with path.open("rb") as fh:
        return tomllib.load(fh)


@pytest.fixture(scope="session")
def task() -> TaskGeometry:
    """The reference geometry of ../shared/spec/task-geometry.md."""
    return load_task(REFERENCE_TASK_FILE)


@pytest.fixture(scope="session")
def offset_task() -> TaskGeometry:
    """A second geometry: top rebate offset, wider rebates, a wider spindle."""
    return load_task(OFFSET_TASK_FILE)


@pytest.fixture(scope="session")
def raw_task() -> dict:
    return load_raw(REFERENCE_TASK_FILE)


@pytest.fixture(scope="session")
def raw_offset_task() -> dict:
    return load_raw(OFFSET_TASK_FILE)


@pytest.fixture(scope="session")
def default_plan_file(tmp_path_factory) -> Path:
    """The embedded default demonstrations fitted and denoised, as `pbd run` does: plan.json."""
    from pbd import pipeline

    out = tmp_path_factory.mktemp("default_plan")
    task = load_task(REFERENCE_TASK_FILE)
    demos = pipeline.load_demos([pipeline.default_demos_dir()], task)
    pipeline.fit(task, demos, out=out / "model.json")
    pipeline.denoise(task, demos, out / "model.json", out / "plan.json")
    return out / "plan.json"


@pytest.fixture(scope="session")
def panda():
    """The default robot (Franka Panda from example-robot-data, config/robots/panda.toml)."""
    from robot.config import load_robot_config
    from robot.kinematics import RobotModel

    return RobotModel(load_robot_config(ROOT / "config" / "robots" / "panda.toml"))


@pytest.fixture(scope="session")
def default_trajectory_file(default_plan_file, tmp_path_factory) -> Path:
    """The default plan retargeted onto the default robot (pbd retarget): trajectory.csv."""
    from pbd import pipeline

    out = tmp_path_factory.mktemp("default_trajectory") / "trajectory.csv"
    pipeline.retarget(load_task(REFERENCE_TASK_FILE), default_plan_file, out=out, report=out.with_suffix(".md"))
    return out


@pytest.fixture(scope="session")
def sim_demos(task) -> list:
    """The simulator's six demonstrations of the reference task, seed 0 (pbd.pipeline.demo_set)."""
    from pbd.pipeline import demo_set

    return demo_set(task, 0)


@pytest.fixture(scope="session")
def sim_learned(task, sim_demos):
    """What learning makes of ``sim_demos`` (refined labels, the holder fit)."""
    return quiet_learn(task, sim_demos)


def quiet_learn(task: TaskGeometry, demos: list, segmentation: str = "refined"):
    """pbd.learn.pipeline.learn without its warnings about unidentified surfaces (expected)."""
    import logging

    from pbd.learn.pipeline import learn

    logging.disable(logging.WARNING)
    try:
        return learn(task, demos, segmentation)
    finally:
        logging.disable(logging.NOTSET)
